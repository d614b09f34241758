//! Target localization (the paper's): from a detected box and the aligned depth image to the
//! target's position in the camera frame.
//!
//! A k×k window at the box centre, k = 5 if min(w, h) > 5 px else ⌊min(w, h)⌋ (at least 1), is
//! averaged over its valid depth pixels only (0 = no depth, RealSense doc/projection.md); the box
//! centre is then deprojected at that depth with the pinhole model, which is what
//! `rs2_deproject_pixel_to_point` computes for the D435's all-zero distortion coefficients
//! (reference devices.md §4). Result: (x_t, y_t, z_t) in metres, camera optical frame: +x right,
//! +y down, +z forward.
//!
//! Pixel convention: box coordinates are continuous, pixel (u, v) covering [u, u+1)×[v, v+1) (the
//! anchor centres of docs/CONTRACTS.md sit at (j + 0.5)·stride); librealsense puts pixel (0, 0)'s
//! centre at (0, 0). So the deprojected pixel is (cx − 0.5, cy − 0.5) and the window holds the
//! k pixels per axis whose centres lie closest around the box centre.

use super::obb::Obb;

/// Pinhole intrinsics of the (depth-aligned) colour image and the depth unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    /// Principal point, librealsense convention (pixel centres at integers).
    pub ppx: f64,
    pub ppy: f64,
    /// Metres per raw depth unit (0.001 on a D435 by default; read it from the device).
    pub depth_scale_m: f64,
}

impl Intrinsics {
    /// `rs2_deproject_pixel_to_point` without distortion: pixel (librealsense convention) and depth
    /// in metres → point in the camera frame, metres.
    pub fn deproject(&self, u: f64, v: f64, depth_m: f64) -> [f64; 3] {
        let x = (u - self.ppx) / self.fx;
        let y = (v - self.ppy) / self.fy;
        [depth_m * x, depth_m * y, depth_m]
    }
}

/// Where the target is, and how much depth supported it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Target {
    /// (x_t, y_t, z_t): camera optical frame (+x right, +y down, +z forward), metres.
    pub p_cam_m: [f64; 3],
    /// Side of the window used, pixels.
    pub window_px: usize,
    /// Pixels of the window that had depth.
    pub valid_px: usize,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LocalizeError {
    #[error("localize: box centre ({cx:.1}, {cy:.1}) is outside the {width}x{height} depth image")]
    OutsideImage {
        cx: f64,
        cy: f64,
        width: usize,
        height: usize,
    },
    #[error("localize: no valid depth in the {window}x{window} window at ({cx:.1}, {cy:.1})")]
    NoDepth { cx: f64, cy: f64, window: usize },
    #[error("localize: depth image has {got} values, want {width}x{height}")]
    DepthSize {
        got: usize,
        width: usize,
        height: usize,
    },
    #[error("localize: box is not finite")]
    NotFinite,
}

/// The window side for a box: 5, or the box's short side when it is 5 px or less.
pub fn window_size(obb: &Obb) -> usize {
    let m = obb.w.abs().min(obb.h.abs());
    if m > 5.0 {
        5
    } else {
        (m.floor() as usize).max(1)
    }
}

/// Localizes the target of `obb` in a row-major `width`×`height` depth image (raw units).
pub fn localize(
    obb: &Obb,
    depth: &[u16],
    width: usize,
    height: usize,
    intr: &Intrinsics,
) -> Result<Target, LocalizeError> {
    if depth.len() != width * height {
        return Err(LocalizeError::DepthSize {
            got: depth.len(),
            width,
            height,
        });
    }
    if !obb.is_finite() {
        return Err(LocalizeError::NotFinite);
    }
    let (cx, cy) = (obb.cx, obb.cy);
    if cx < 0.0 || cy < 0.0 || cx >= width as f64 || cy >= height as f64 {
        return Err(LocalizeError::OutsideImage {
            cx,
            cy,
            width,
            height,
        });
    }
    let k = window_size(obb);
    // The k pixels whose centres (u + 0.5) are centred on cx; clipped at the image border.
    let start = |c: f64, n: usize| -> (usize, usize) {
        let s = (c - k as f64 / 2.0).round().max(0.0) as usize;
        (s.min(n - 1), (s + k).min(n))
    };
    let (u0, u1) = start(cx, width);
    let (v0, v1) = start(cy, height);
    let (mut sum, mut valid) = (0u64, 0usize);
    for v in v0..v1 {
        for &d in &depth[v * width + u0..v * width + u1] {
            if d != 0 {
                sum += d as u64;
                valid += 1;
            }
        }
    }
    if valid == 0 {
        return Err(LocalizeError::NoDepth { cx, cy, window: k });
    }
    let z_m = sum as f64 / valid as f64 * intr.depth_scale_m;
    Ok(Target {
        p_cam_m: intr.deproject(cx - 0.5, cy - 0.5, z_m),
        window_px: k,
        valid_px: valid,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const INTR: Intrinsics = Intrinsics {
        fx: 306.2,
        fy: 305.3,
        ppx: 209.1,
        ppy: 118.9,
        depth_scale_m: 0.001,
    };

    fn plane(width: usize, height: usize, raw: u16) -> Vec<u16> {
        vec![raw; width * height]
    }

    #[test]
    fn deprojects_the_centre_at_the_mean_depth() {
        let depth = plane(424, 240, 1500);
        let b = Obb::new(300.5, 60.5, 40.0, 12.0, 0.3);
        let t = localize(&b, &depth, 424, 240, &INTR).unwrap();
        assert_eq!((t.window_px, t.valid_px), (5, 25));
        let want = [
            1.5 * (300.0 - 209.1) / 306.2,
            1.5 * (60.0 - 118.9) / 305.3,
            1.5,
        ];
        for a in 0..3 {
            assert!(
                (t.p_cam_m[a] - want[a]).abs() < 1e-12,
                "{:?} vs {want:?}",
                t.p_cam_m
            );
        }
        // At the principal point the target is straight ahead.
        let b = Obb::new(209.6, 119.4, 40.0, 12.0, 0.0);
        let t = localize(&b, &depth, 424, 240, &INTR).unwrap();
        assert!(t.p_cam_m[0].abs() < 1e-12 && t.p_cam_m[1].abs() < 1e-12);
    }

    #[test]
    fn invalid_depth_is_left_out_of_the_mean() {
        let (w, h) = (100, 50);
        let mut depth = plane(w, h, 0);
        // Window for cx = cy = 20.5 is 18..23 on both axes; put 2 m and 1 m in, holes elsewhere.
        depth[20 * w + 20] = 2000;
        depth[19 * w + 22] = 1000;
        depth[25 * w + 25] = 9000; // outside the window
        let t = localize(&Obb::new(20.5, 20.5, 30.0, 10.0, 0.0), &depth, w, h, &INTR).unwrap();
        assert_eq!(t.valid_px, 2);
        assert!((t.p_cam_m[2] - 1.5).abs() < 1e-12);
    }

    #[test]
    fn small_boxes_shrink_the_window() {
        assert_eq!(window_size(&Obb::new(0.0, 0.0, 30.0, 5.0, 0.0)), 5);
        assert_eq!(window_size(&Obb::new(0.0, 0.0, 30.0, 5.1, 0.0)), 5);
        assert_eq!(window_size(&Obb::new(0.0, 0.0, 30.0, 3.7, 0.0)), 3);
        assert_eq!(window_size(&Obb::new(0.0, 0.0, 30.0, 0.2, 0.0)), 1);
        let (w, h) = (20, 20);
        let mut depth = plane(w, h, 0);
        depth[10 * w + 10] = 800;
        depth[10 * w + 12] = 4000; // outside a 3×3 window at pixel 10 (9..12)
        let t = localize(&Obb::new(10.5, 10.5, 9.0, 3.0, 0.0), &depth, w, h, &INTR).unwrap();
        assert_eq!((t.window_px, t.valid_px), (3, 1));
        assert!((t.p_cam_m[2] - 0.8).abs() < 1e-12);
    }

    #[test]
    fn errors_never_panic() {
        let depth = plane(10, 10, 0);
        let b = Obb::new(5.0, 5.0, 8.0, 8.0, 0.0);
        assert!(matches!(
            localize(&b, &depth, 10, 10, &INTR),
            Err(LocalizeError::NoDepth { .. })
        ));
        let far = Obb::new(50.0, 5.0, 8.0, 8.0, 0.0);
        assert!(matches!(
            localize(&far, &depth, 10, 10, &INTR),
            Err(LocalizeError::OutsideImage { .. })
        ));
        assert!(matches!(
            localize(&b, &depth[..5], 10, 10, &INTR),
            Err(LocalizeError::DepthSize { .. })
        ));
        let nan = Obb::new(f64::NAN, 5.0, 8.0, 8.0, 0.0);
        assert_eq!(
            localize(&nan, &depth, 10, 10, &INTR),
            Err(LocalizeError::NotFinite)
        );
        // A box at the very corner: the window is clipped, not out of bounds.
        let mut depth = plane(10, 10, 0);
        depth[99] = 1234;
        let t = localize(&Obb::new(9.9, 9.9, 8.0, 8.0, 0.0), &depth, 10, 10, &INTR).unwrap();
        assert_eq!(t.valid_px, 1);
    }
}
