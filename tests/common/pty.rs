//! A real pty pair in raw mode, the serial port of the link tests: the link opens the slave's
//! path as `serial:PATH:BAUD`, the test plays the other device on the master.

use std::os::fd::FromRawFd;

/// The master as a file, the slave's fd (keep it open until the end, so the slave stays
/// configured raw) and the slave's path.
pub fn open_raw() -> (std::fs::File, libc::c_int, String) {
    // SAFETY: openpty writes two fds and a NUL-terminated name into buffers we own; the
    // termios calls only touch the slave fd it returned.
    unsafe {
        let (mut m, mut s) = (0, 0);
        let mut name = [0 as libc::c_char; 128];
        let rc = libc::openpty(
            &mut m,
            &mut s,
            name.as_mut_ptr(),
            std::ptr::null(),
            std::ptr::null(),
        );
        assert_eq!(rc, 0, "openpty");
        // Raw from the start, so nothing written is echoed or line-edited.
        let mut tio: libc::termios = std::mem::zeroed();
        libc::tcgetattr(s, &mut tio);
        libc::cfmakeraw(&mut tio);
        libc::tcsetattr(s, libc::TCSANOW, &tio);
        let path = std::ffi::CStr::from_ptr(name.as_ptr())
            .to_str()
            .expect("pty names are ASCII")
            .to_string();
        (std::fs::File::from_raw_fd(m), s, path)
    }
}
