"""Writes tests/fixtures/vision/sitl_frame_8x6.agf with the SIMULATOR's own encoder.

Parity fixture: the bytes come from `sitl/aerograsp_sitl/camera.py:encode_frame` (the vehicle
author's server), so `tests/vision_frame_parity.rs` checks that the Rust parser reads exactly what
the simulator sends. Pattern (the Rust test recomputes it): pixel i of 48 has RGB
((7i) mod 256, (7i+1) mod 256, (7i+2) mod 256) and depth (131·i) mod 65536 mm (pixel 0: no depth);
seq 42, stamp_us 1234567890123, fx 308.0, fy 307.5, cx 4.0, cy 3.0, depth_scale 0.001.

    .venv/bin/python tests/py/make_frame_fixture.py [SITL_DIR] [OUT]
"""

import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


def main() -> None:
    sitl = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO / "sitl"
    out = Path(sys.argv[2]) if len(sys.argv) > 2 else REPO / "tests/fixtures/vision/sitl_frame_8x6.agf"
    sys.path.insert(0, str(sitl))
    from aerograsp_sitl.camera import encode_frame

    w, h = 8, 6
    i = np.arange(w * h)
    rgb = np.stack([(7 * i) % 256, (7 * i + 1) % 256, (7 * i + 2) % 256], axis=-1).astype(np.uint8).reshape(h, w, 3)
    depth = ((131 * i) % 65536).astype(np.uint16).reshape(h, w)
    intr = {"fx": 308.0, "fy": 307.5, "cx": 4.0, "cy": 3.0, "depth_scale": 0.001}
    out.write_bytes(encode_frame(42, 1234567890123, rgb, depth, intr))
    print(f"{out}: {out.stat().st_size} bytes")


if __name__ == "__main__":
    main()
