//! Test support: real pty pairs and device emulators that run on the master side in a thread.
//!
//! The emulators parse and build their bytes by hand, not with the crate's codec, so an encoder
//! and decoder that agree with each other but not with the protocol would still fail here.
//! Every emulator stops (flag + poll timeout) and is joined when its handle drops.

#![allow(dead_code)]

use std::collections::VecDeque;
use std::ffi::CStr;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// One pty pair: the master fd (the "device" side) and the slave path the driver opens.
pub struct Pty {
    pub master: OwnedFd,
    pub slave_path: String,
    /// Held open so the master never reads EIO between driver opens, and so the slave is raw
    /// before any device byte arrives (a cooked slave would echo them back to the device).
    pub slave: OwnedFd,
}

fn check(rc: libc::c_int, what: &str) -> std::io::Result<libc::c_int> {
    if rc < 0 {
        let e = std::io::Error::last_os_error();
        return Err(std::io::Error::new(e.kind(), format!("{what}: {e}")));
    }
    Ok(rc)
}

impl Pty {
    pub fn open() -> std::io::Result<Pty> {
        unsafe {
            let m = check(
                // Close-on-exec: a child process (the CLI under test) must not inherit the
                // master, or closing it here would no longer hang the port up.
                libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY | libc::O_CLOEXEC),
                "posix_openpt",
            )?;
            let master = OwnedFd::from_raw_fd(m);
            check(libc::grantpt(m), "grantpt")?;
            check(libc::unlockpt(m), "unlockpt")?;
            let mut name = [0 as libc::c_char; 128];
            check(
                libc::ptsname_r(m, name.as_mut_ptr(), name.len()),
                "ptsname_r",
            )?;
            let slave_path = CStr::from_ptr(name.as_ptr()).to_string_lossy().into_owned();
            let s = check(
                libc::open(
                    name.as_ptr(),
                    libc::O_RDWR | libc::O_NOCTTY | libc::O_CLOEXEC,
                ),
                "open slave",
            )?;
            let slave = OwnedFd::from_raw_fd(s);
            let mut t: libc::termios = std::mem::zeroed();
            check(libc::tcgetattr(s, &mut t), "tcgetattr")?;
            libc::cfmakeraw(&mut t);
            check(libc::tcsetattr(s, libc::TCSANOW, &t), "tcsetattr")?;
            Ok(Pty {
                master,
                slave_path,
                slave,
            })
        }
    }
}

/// Waits up to `timeout` for `fd` to be readable.
fn readable(fd: RawFd, timeout: Duration) -> bool {
    let mut p = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    let rc = unsafe { libc::poll(&mut p, 1, timeout.as_millis() as libc::c_int) };
    rc > 0 && (p.revents & libc::POLLIN) != 0
}

fn read_fd(fd: RawFd, buf: &mut [u8]) -> usize {
    let n = unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) };
    if n < 0 {
        0
    } else {
        n as usize
    }
}

fn write_fd(fd: RawFd, mut bytes: &[u8]) {
    while !bytes.is_empty() {
        let n = unsafe { libc::write(fd, bytes.as_ptr().cast(), bytes.len()) };
        if n <= 0 {
            return;
        }
        bytes = &bytes[n as usize..];
    }
}

struct Stopper {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Drop for Stopper {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

// ---------------------------------------------------------------------------------------------
// LX servo bus emulator

/// Something to do to the next reply the emulator sends.
#[derive(Debug, Clone)]
pub enum Fault {
    /// Flip the low bit of the reply's checksum.
    FlipChecksum,
    /// Send these bytes just before the next reply.
    GarbageFirst(Vec<u8>),
    /// Say nothing to the next request that wants a reply.
    Silence,
    /// Flip a bit in the echo of the next bytes received (a bus collision), while the servo
    /// still hears the request right and answers it.
    CorruptEcho,
    /// Send the next reply this long after the request (later than the driver waits), while
    /// the emulator keeps serving other requests.
    Late(Duration),
    /// On the next frame received, close the master: the port vanishes mid-request, as when a
    /// USB adapter is pulled.
    Unplug,
}

#[derive(Debug, Clone)]
pub struct Servo {
    pub id: u8,
    pub pos_units: i16,
    pub vin_mv: u16,
    pub temp_c: u8,
    pub loaded: bool,
    pub offset_units: i8,
    /// What ANGLE_OFFSET_WRITE stored.
    pub saved_offset_units: Option<i8>,
    pub limit_min_units: u16,
    pub limit_max_units: u16,
    pub motor: bool,
    pub speed: i16,
    /// The byte OR_MOTOR_MODE_READ sends between mode and speed (the doc says 0).
    pub mode_unused_byte: u8,
}

impl Servo {
    pub fn new(id: u8, pos_units: i16) -> Servo {
        Servo {
            id,
            pos_units,
            vin_mv: 7400,
            temp_c: 31,
            loaded: false,
            offset_units: 0,
            saved_offset_units: None,
            limit_min_units: 0,
            limit_max_units: 1000,
            motor: false,
            speed: 0,
            mode_unused_byte: 0,
        }
    }
}

#[derive(Debug, Default)]
pub struct BusState {
    pub servos: Vec<Servo>,
    pub faults: VecDeque<Fault>,
    /// Every well-formed frame the emulator received, as raw bytes.
    pub received: Vec<Vec<u8>>,
    pub bad_frames: usize,
    /// Replies held back by [`Fault::Late`], with when to send them.
    late: Vec<(Instant, Vec<u8>)>,
    pub unplugged: bool,
}

pub struct ServoBusEmu {
    pub state: Arc<Mutex<BusState>>,
    _stopper: Stopper,
    pub slave_path: String,
    _slave: OwnedFd,
}

fn lx_sum(bytes: &[u8]) -> u8 {
    !bytes.iter().fold(0u8, |a, &b| a.wrapping_add(b))
}

pub fn lx_frame(id: u8, cmd: u8, params: &[u8]) -> Vec<u8> {
    let mut f = vec![0x55, 0x55, id, params.len() as u8 + 3, cmd];
    f.extend_from_slice(params);
    f.push(lx_sum(&f[2..]));
    f
}

impl ServoBusEmu {
    /// Starts a bus with these servos; `echo` repeats every received byte, as a single-wire
    /// half-duplex bus does (without it, the bus is an adapter with a tri-state buffer).
    pub fn start(servos: Vec<Servo>, echo: bool) -> ServoBusEmu {
        let Pty {
            master,
            slave_path,
            slave,
        } = Pty::open().expect("open pty");
        let state = Arc::new(Mutex::new(BusState {
            servos,
            ..BusState::default()
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (state, stop) = (state.clone(), stop.clone());
            std::thread::spawn(move || lx_loop(master, &state, &stop, echo))
        };
        ServoBusEmu {
            slave_path,
            state,
            _stopper: Stopper {
                stop,
                thread: Some(thread),
            },
            _slave: slave,
        }
    }

    pub fn push_fault(&self, f: Fault) {
        self.state.lock().unwrap().faults.push_back(f);
    }

    pub fn received(&self) -> Vec<Vec<u8>> {
        self.state.lock().unwrap().received.clone()
    }

    pub fn servo(&self, id: u8) -> Option<Servo> {
        let st = self.state.lock().unwrap();
        st.servos.iter().find(|s| s.id == id).cloned()
    }

    pub fn with_servo(&self, id: u8, f: impl FnOnce(&mut Servo)) {
        let mut st = self.state.lock().unwrap();
        if let Some(s) = st.servos.iter_mut().find(|s| s.id == id) {
            f(s);
        }
    }
}

fn lx_loop(master: OwnedFd, state: &Mutex<BusState>, stop: &AtomicBool, echo: bool) {
    let fd = master.as_raw_fd();
    let mut rx: Vec<u8> = Vec::new();
    let mut buf = [0u8; 256];
    while !stop.load(Ordering::SeqCst) {
        let wait = {
            let mut st = state.lock().unwrap();
            let now = Instant::now();
            let (due, later): (Vec<_>, Vec<_>) = st.late.drain(..).partition(|(t, _)| *t <= now);
            st.late = later;
            drop(st);
            for (_, reply) in due {
                write_fd(fd, &reply);
            }
            let st = state.lock().unwrap();
            st.late
                .iter()
                .map(|(t, _)| t.saturating_duration_since(now))
                .min()
                .unwrap_or(Duration::from_millis(20))
                .min(Duration::from_millis(20))
        };
        if !readable(fd, wait) {
            continue;
        }
        let n = read_fd(fd, &mut buf);
        if n == 0 {
            std::thread::sleep(Duration::from_millis(5));
            continue;
        }
        if echo {
            let mut e = buf[..n].to_vec();
            let mut st = state.lock().unwrap();
            if matches!(st.faults.front(), Some(Fault::CorruptEcho)) {
                st.faults.pop_front();
                e[n - 1] ^= 0x04;
            }
            drop(st);
            write_fd(fd, &e);
        }
        rx.extend_from_slice(&buf[..n]);
        // Hand-rolled frame hunt: header, length 3..=7, checksum.
        loop {
            let Some(start) = rx.windows(2).position(|w| w == [0x55, 0x55]) else {
                rx.clear();
                break;
            };
            rx.drain(..start);
            if rx.len() < 4 {
                break;
            }
            let len = usize::from(rx[3]);
            if !(3..=7).contains(&len) {
                rx.drain(..1);
                state.lock().unwrap().bad_frames += 1;
                continue;
            }
            if rx.len() < len + 3 {
                break;
            }
            let frame: Vec<u8> = rx.drain(..len + 3).collect();
            if lx_sum(&frame[2..len + 2]) != frame[len + 2] {
                state.lock().unwrap().bad_frames += 1;
                continue;
            }
            {
                let mut st = state.lock().unwrap();
                if matches!(st.faults.front(), Some(Fault::Unplug)) {
                    st.faults.pop_front();
                    st.received.push(frame);
                    st.unplugged = true;
                    drop(st);
                    // Closing the only master fd hangs up every open slave.
                    drop(master);
                    return;
                }
            }
            if let Some(reply) = lx_handle(state, &frame) {
                // A little turnaround, as a servo's MCU needs.
                std::thread::sleep(Duration::from_micros(300));
                write_fd(fd, &reply);
            }
        }
    }
}

fn lx_handle(state: &Mutex<BusState>, frame: &[u8]) -> Option<Vec<u8>> {
    let mut st = state.lock().unwrap();
    st.received.push(frame.to_vec());
    let (id, cmd) = (frame[2], frame[4]);
    let p = &frame[5..frame.len() - 1];
    let u16_at = |i: usize| u16::from_le_bytes([p[i], p[i + 1]]);
    let mut reply = None;
    for s in st.servos.iter_mut() {
        if s.id != id && id != 0xFE {
            continue;
        }
        let r = match (cmd, p.len()) {
            (1, 4) => {
                s.pos_units = u16_at(0) as i16;
                None
            }
            (12, 0) => None,
            (13, 1) => {
                s.id = p[0];
                None
            }
            (17, 1) => {
                s.offset_units = p[0] as i8;
                None
            }
            (18, 0) => {
                s.saved_offset_units = Some(s.offset_units);
                None
            }
            (20, 4) => {
                (s.limit_min_units, s.limit_max_units) = (u16_at(0), u16_at(2));
                None
            }
            (29, 4) => {
                s.motor = p[0] == 1;
                s.speed = u16_at(2) as i16;
                None
            }
            (31, 1) => {
                s.loaded = p[0] == 1;
                None
            }
            (14, 0) => Some(lx_frame(s.id, 14, &[s.id])),
            (19, 0) => Some(lx_frame(s.id, 19, &[s.offset_units as u8])),
            (21, 0) => {
                let mut q = s.limit_min_units.to_le_bytes().to_vec();
                q.extend_from_slice(&s.limit_max_units.to_le_bytes());
                Some(lx_frame(s.id, 21, &q))
            }
            (26, 0) => Some(lx_frame(s.id, 26, &[s.temp_c])),
            (27, 0) => Some(lx_frame(s.id, 27, &s.vin_mv.to_le_bytes())),
            (28, 0) => Some(lx_frame(s.id, 28, &s.pos_units.to_le_bytes())),
            (30, 0) => {
                let [lo, hi] = s.speed.to_le_bytes();
                let q = [u8::from(s.motor), s.mode_unused_byte, lo, hi];
                Some(lx_frame(s.id, 30, &q))
            }
            (32, 0) => Some(lx_frame(s.id, 32, &[u8::from(s.loaded)])),
            _ => None,
        };
        // No servo answers a broadcast except ID_READ.
        if id != 0xFE || cmd == 14 {
            reply = reply.or(r);
        }
    }
    let mut reply = reply?;
    match st.faults.pop_front() {
        Some(Fault::FlipChecksum) => {
            let last = reply.len() - 1;
            reply[last] ^= 0x01;
        }
        Some(Fault::GarbageFirst(mut g)) => {
            g.extend_from_slice(&reply);
            reply = g;
        }
        Some(Fault::Silence) => return None,
        Some(Fault::Late(after)) => {
            st.late.push((Instant::now() + after, reply));
            return None;
        }
        Some(f @ (Fault::CorruptEcho | Fault::Unplug)) => st.faults.push_front(f),
        None => {}
    }
    Some(reply)
}

// ---------------------------------------------------------------------------------------------
// GY-53 emulator

#[derive(Debug, Default)]
pub struct Gy53State {
    pub mode: u8,
    pub distance_mm: u16,
    /// Raw bytes still to send, in chunks of `chunk` bytes.
    pub script: VecDeque<u8>,
    pub chunk: usize,
    /// Stream a frame every `period_ms` (continuous output) when the script is empty.
    pub continuous: bool,
    pub period_ms: u64,
    pub commands: Vec<[u8; 3]>,
}

pub struct Gy53Emu {
    pub state: Arc<Mutex<Gy53State>>,
    pub slave_path: String,
    _stopper: Stopper,
    _pty: Arc<Pty>,
}

pub fn gy53_frame(distance_mm: u16, mode: u8) -> [u8; 8] {
    let [dh, dl] = distance_mm.to_be_bytes();
    let mut f = [0x5A, 0x5A, 0x15, 0x03, dh, dl, mode, 0];
    f[7] = f[..7].iter().fold(0u8, |a, &b| a.wrapping_add(b));
    f
}

impl Gy53Emu {
    pub fn start(state: Gy53State) -> Gy53Emu {
        let pty = Arc::new(Pty::open().expect("open pty"));
        let state = Arc::new(Mutex::new(state));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (pty, state, stop) = (pty.clone(), state.clone(), stop.clone());
            std::thread::spawn(move || gy53_loop(&pty, &state, &stop))
        };
        Gy53Emu {
            slave_path: pty.slave_path.clone(),
            state,
            _stopper: Stopper {
                stop,
                thread: Some(thread),
            },
            _pty: pty,
        }
    }
}

fn gy53_loop(pty: &Pty, state: &Mutex<Gy53State>, stop: &AtomicBool) {
    let fd = pty.master.as_raw_fd();
    let mut rx: Vec<u8> = Vec::new();
    let mut buf = [0u8; 64];
    while !stop.load(Ordering::SeqCst) {
        let (out, period) = {
            let mut st = state.lock().unwrap();
            let n = st.chunk.max(1).min(st.script.len());
            let mut out: Vec<u8> = st.script.drain(..n).collect();
            if out.is_empty() && st.continuous {
                out.extend_from_slice(&gy53_frame(st.distance_mm, st.mode));
            }
            (out, st.period_ms.max(1))
        };
        write_fd(fd, &out);
        if readable(fd, Duration::from_millis(period)) {
            let n = read_fd(fd, &mut buf);
            rx.extend_from_slice(&buf[..n]);
            while let Some(start) = rx.iter().position(|&b| b == 0xA5) {
                rx.drain(..start);
                if rx.len() < 3 {
                    break;
                }
                let c = [rx[0], rx[1], rx[2]];
                rx.drain(..3);
                if c[2] != 0xA5u8.wrapping_add(c[1]) {
                    continue;
                }
                let mut st = state.lock().unwrap();
                st.commands.push(c);
                match c[1] {
                    0x50..=0x53 => st.mode = c[1] - 0x50,
                    0x45 => st.continuous = true,
                    0x15 => {
                        st.continuous = false;
                        let f = gy53_frame(st.distance_mm, st.mode);
                        st.script.extend(f);
                    }
                    _ => {}
                }
            }
        }
    }
}
