//! The address forms of `link.address` and `vio.address` (`udpin:HOST:PORT`, `udpout:HOST:PORT`,
//! `tcpin:HOST:PORT`, `tcpout:HOST:PORT`, `serial:DEVICE:BAUD`), parsed here so that
//! `check-config` rejects a typo before the link tries to open it.

use std::net::{IpAddr, SocketAddr};

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Address {
    UdpIn(SocketAddr),
    UdpOut(String, u16),
    TcpIn(SocketAddr),
    TcpOut(String, u16),
    Serial { device: String, baud: u32 },
}

/// Parses one address; the error says which part is wrong.
pub fn parse_address(text: &str) -> Result<Address, String> {
    let Some((scheme, rest)) = text.split_once(':') else {
        return Err(format!(
            "'{text}' has no scheme (expected udpin:, udpout:, tcpin:, tcpout: or serial:)"
        ));
    };
    match scheme {
        "udpin" | "tcpin" => {
            let (host, port) = host_port(text, rest)?;
            let ip: IpAddr = host
                .parse()
                .map_err(|_| format!("'{text}': '{host}' is not an IP address to listen on"))?;
            let addr = SocketAddr::new(ip, port);
            Ok(if scheme == "udpin" {
                Address::UdpIn(addr)
            } else {
                Address::TcpIn(addr)
            })
        }
        "udpout" | "tcpout" => {
            let (host, port) = host_port(text, rest)?;
            if host.is_empty() {
                return Err(format!("'{text}': host is empty"));
            }
            if port == 0 {
                return Err(format!("'{text}': port 0 cannot be sent to"));
            }
            let host = host.to_string();
            Ok(if scheme == "udpout" {
                Address::UdpOut(host, port)
            } else {
                Address::TcpOut(host, port)
            })
        }
        "serial" => {
            let Some((device, baud)) = rest.rsplit_once(':') else {
                return Err(format!("'{text}': expected serial:DEVICE:BAUD"));
            };
            if device.is_empty() {
                return Err(format!("'{text}': serial device is empty"));
            }
            let baud: u32 = baud
                .parse()
                .map_err(|_| format!("'{text}': baud '{baud}' is not a number"))?;
            if baud == 0 {
                return Err(format!("'{text}': baud must be > 0"));
            }
            Ok(Address::Serial {
                device: device.to_string(),
                baud,
            })
        }
        other => Err(format!(
            "'{text}': unknown scheme '{other}' (expected udpin, udpout, tcpin, tcpout or serial)"
        )),
    }
}

fn host_port<'a>(text: &str, rest: &'a str) -> Result<(&'a str, u16), String> {
    let Some((host, port)) = rest.rsplit_once(':') else {
        return Err(format!("'{text}': expected HOST:PORT after the scheme"));
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let port: u16 = port
        .parse()
        .map_err(|_| format!("'{text}': port '{port}' is not a number in 0..=65535"))?;
    Ok((host, port))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_form() {
        assert_eq!(
            parse_address("udpin:0.0.0.0:14540"),
            Ok(Address::UdpIn("0.0.0.0:14540".parse().unwrap()))
        );
        assert_eq!(
            parse_address("udpout:localhost:14580"),
            Ok(Address::UdpOut("localhost".into(), 14580))
        );
        assert!(matches!(
            parse_address("tcpin:127.0.0.1:0"),
            Ok(Address::TcpIn(_))
        ));
        assert!(matches!(
            parse_address("tcpout:10.0.0.2:5760"),
            Ok(Address::TcpOut(..))
        ));
        assert_eq!(
            parse_address("serial:/dev/ttyTHS2:921600"),
            Ok(Address::Serial {
                device: "/dev/ttyTHS2".into(),
                baud: 921600
            })
        );
    }

    #[test]
    fn rejects_with_the_bad_part_named() {
        assert!(parse_address("udp:1.2.3.4:5")
            .unwrap_err()
            .contains("unknown scheme 'udp'"));
        assert!(parse_address("udpin:0.0.0.0:99999")
            .unwrap_err()
            .contains("port '99999'"));
        assert!(parse_address("udpin:myhost:1")
            .unwrap_err()
            .contains("'myhost'"));
        assert!(parse_address("serial:/dev/x:fast")
            .unwrap_err()
            .contains("baud 'fast'"));
        assert!(parse_address("14540").unwrap_err().contains("no scheme"));
    }
}
