//! Benchmark: POS_READ round trips through `LxBus` on a real pty (tokio-serial) against the test
//! servo-bus emulator, echo on. Prints median and p99. A pty has no baud rate, so this measures
//! the software path (driver, kernel pty, emulator thread), not the 115200-baud wire, which adds
//! about 1.2 ms per POS_READ (6 + 8 bytes at 86.8 µs).
//!
//! `cargo run -p firmware-bridge --example lx_pty_roundtrip [N]`

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::{Duration, Instant};

use common::{Servo, ServoBusEmu};
use firmware_bridge::driver::{open_lx_port, BusConfig, Echo, LxBus};

#[tokio::main(flavor = "current_thread")]
async fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(1000);
    let emu = ServoBusEmu::start(vec![Servo::new(1, 500)], true);
    let port = match open_lx_port(&emu.slave_path) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(1);
        }
    };
    let cfg = BusConfig {
        timeout: Duration::from_millis(200),
        tries: 3,
        echo: Echo::Expect,
    };
    let mut bus = LxBus::new(port, cfg);
    let mut us = Vec::with_capacity(n);
    for _ in 0..n {
        let t0 = Instant::now();
        if let Err(e) = bus.read_position(1).await {
            eprintln!("{e}");
            std::process::exit(1);
        }
        us.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    us.sort_by(f64::total_cmp);
    let pct = |p: f64| us[((us.len() - 1) as f64 * p).round() as usize];
    println!(
        "POS_READ round trip over pty, n={n}: median {:.0} µs, p99 {:.0} µs, max {:.0} µs (emulator turnaround 300 µs included); retries {}",
        pct(0.5),
        pct(0.99),
        us[us.len() - 1],
        bus.stats().retries
    );
}
