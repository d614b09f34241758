"""Domain-randomised MuJoCo scenes of bottles seen from the drone's forward camera, with exact labels.

The scene family is the simulator's (a bottle on the floor or on a cube, D435-like colour camera at
424x240), widened by domain randomisation (Tobin et al. 2017): bottle shape, size, colour,
transparency and label band; tilt 0-180 deg; procedural floor/wall/sky textures; lights; camera
height, pitch and roll; distractors (cans, boxes, sticks, leaves, stones); blur, noise, exposure.

One `ShardScene` is one compiled MuJoCo model (its textures drawn from the shard seed); every image
re-poses and re-colours it through the model arrays, so a shard needs one compile and one GL context.
Labels come from the bottle's own 3D geometry projected with the camera's pinhole model: the box is
aligned with the projected bottle axis (the direction a gripper cares about), long side `w`,
theta in [0, pi); boxes with w/h < ANGLE_MIN_ASPECT (upright bottles seen from above) are marked
angle-free. Only bottles whole inside the frame are placed, so there is no truncated box to argue
about; what stands in front of a bottle is not controlled, so each bottle records `visible_frac`, the
share of its silhouette in view (`visible_fractions`), and data.VISIBLE_MIN turns it into VOC's
"difficult" flag.
"""

from __future__ import annotations

import io
import math
import os
import tempfile

import numpy as np
from PIL import Image, ImageFilter

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402

from .geometry import PI

WIDTH, HEIGHT = 424, 240
FX = FY = 308.0  # D435 colour stream scaled to 424x240 (about 69 x 42 deg field of view)
CX, CY = WIDTH / 2, HEIGHT / 2
ANGLE_MIN_ASPECT = 1.2
MAX_BOTTLES = 2
N_FLOOR_TEX = 6
DISTRACTORS = {"can": 3, "box": 3, "stick": 4, "leaf": 5, "stone": 3}

# Scene parameter ranges, recorded with every shard so a data set can be described exactly.
PARAMS = {
    "fx_px": FX, "fy_px": FY, "size": [WIDTH, HEIGHT],
    "cam_height_m": [0.35, 3.0], "cam_pitch_down_deg": [20.0, 90.0], "cam_roll_deg": [-12.0, 12.0],
    "bottle_len_m": [0.12, 0.36], "bottle_radius_m": [0.022, 0.05],
    "p_no_bottle": 0.1, "p_two_bottles": 0.15, "p_on_cube": 0.35,
    "tilt": "45% lying 90+-12, 20% upright 0+-10, 8% upside down 180+-10, 27% uniform 0-180 deg",
    "alpha": [0.25, 1.0], "distractors_per_image": [0, 10],
    "post": "exposure 0.6-1.5, gamma 0.7-1.4, white balance 0.85-1.15, gauss blur p.3 s<=1.3, "
            "motion blur p.2 len 3-9, noise s 0-8, jpeg q 45-95",
}


def _noise(rng, size=256, octaves=5):
    out = np.zeros((size, size))
    amp = 1.0
    for o in range(octaves):
        n = 2 ** (o + 2)
        g = Image.fromarray((rng.random((n, n)) * 255).astype(np.uint8))
        out += amp * np.asarray(g.resize((size, size), Image.BICUBIC), dtype=np.float64) / 255
        amp *= rng.uniform(0.4, 0.7)
    out -= out.min()
    return out / max(out.max(), 1e-9)


def _texture(rng) -> np.ndarray:
    """A procedural 256x256 RGB texture: grass, soil, sand, asphalt, tiles or wild colours."""
    kind = rng.choice(["grass", "soil", "sand", "asphalt", "tiles", "wild", "wood"])
    palettes = {
        "grass": ([0.15, 0.35, 0.08], [0.35, 0.55, 0.15]),
        "soil": ([0.25, 0.17, 0.10], [0.45, 0.33, 0.22]),
        "sand": ([0.65, 0.58, 0.42], [0.85, 0.78, 0.60]),
        "asphalt": ([0.18, 0.18, 0.19], [0.40, 0.40, 0.42]),
        "wood": ([0.40, 0.25, 0.12], [0.65, 0.45, 0.25]),
    }
    if kind in palettes:
        a, b = (np.array(c) * rng.uniform(0.7, 1.3, 3) for c in palettes[kind])
    else:
        a, b = rng.random(3), rng.random(3)
    n = _noise(rng)
    if kind == "grass":
        n = 0.6 * n + 0.4 * _noise(rng, octaves=2) * (rng.random((256, 256)) > 0.5)
    if kind == "wood":
        yy = np.linspace(0, rng.uniform(6, 20) * PI, 256)[:, None]
        n = 0.5 + 0.5 * np.sin(yy + 4 * n)
    img = a[None, None] + (b - a)[None, None] * n[..., None]
    if kind == "tiles":
        t = int(rng.integers(16, 64))
        yy, xx = np.mgrid[0:256, 0:256]
        grout = ((yy % t) < 2) | ((xx % t) < 2)
        img[grout] = rng.random(3) * 0.5
    if rng.random() < 0.3:  # specks: hard negatives for small bright things
        m = rng.random((256, 256)) < rng.uniform(0.001, 0.01)
        img[m] = rng.random(3)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def _rot_z_to(axis, spin=0.0) -> np.ndarray:
    """Rotation matrix whose third column is `axis` (unit), spun by `spin` about it."""
    z = axis / np.linalg.norm(axis)
    ref = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(spin), math.sin(spin)
    x, y = c * x + s * y, -s * x + c * y
    return np.stack([x, y, z], axis=1)


def _quat(R) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(9))
    return q


def _circle(r, z, n=24):
    a = np.linspace(0, 2 * PI, n, endpoint=False)
    return np.stack([r * np.cos(a), r * np.sin(a), np.full(n, z)], axis=1)


class ShardScene:
    """One compiled model for a shard; `render(rng)` draws one randomised image and its labels."""

    def __init__(self, shard_seed: int):
        self.rng = np.random.default_rng([shard_seed, 0xA5])
        self._tmp = tempfile.TemporaryDirectory(prefix="aerograsp_tex_")
        self.model = mujoco.MjModel.from_xml_string(self._xml())
        # geom poses are rewritten per image; "same frame as the body" shortcuts would ignore them
        self.model.geom_sameframe[:] = 0
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, HEIGHT, WIDTH)
        m = self.model
        self.floor_mats = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, f"tex{i}") for i in range(N_FLOOR_TEX)]
        self.gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
        self.bid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)

    def close(self):
        self.renderer.close()
        self._tmp.cleanup()

    # ---------------------------------------------------------------- model
    def _xml(self) -> str:
        rng = self.rng
        tex = []
        for i in range(N_FLOOR_TEX):
            p = os.path.join(self._tmp.name, f"t{i}.png")
            Image.fromarray(_texture(rng)).save(p)
            tex.append(
                f'<texture name="tex{i}" type="2d" file="{p}"/>'
                f'<material name="tex{i}" texture="tex{i}" texrepeat="{rng.uniform(1, 8):.2f} {rng.uniform(1, 8):.2f}"'
                f' texuniform="true" specular="{rng.uniform(0, 0.3):.2f}" shininess="{rng.uniform(0, 0.5):.2f}"/>'
            )
        s1, s2 = rng.random(3), rng.random(3)
        sky = (f'<texture name="sky" type="skybox" builtin="gradient" rgb1="{s1[0]:.2f} {s1[1]:.2f} {s1[2]:.2f}"'
               f' rgb2="{s2[0]:.2f} {s2[1]:.2f} {s2[2]:.2f}" width="64" height="64"/>')
        bottles = []
        for b in range(MAX_BOTTLES):
            bottles.append(
                f'<body name="bottle{b}" pos="0 0 -50">'
                f'<geom name="b{b}_body" type="cylinder" size=".03 .05" contype="0" conaffinity="0"/>'
                f'<geom name="b{b}_shoulder" type="ellipsoid" size=".03 .03 .02" contype="0" conaffinity="0"/>'
                f'<geom name="b{b}_neck" type="cylinder" size=".01 .02" contype="0" conaffinity="0"/>'
                f'<geom name="b{b}_cap" type="cylinder" size=".012 .01" contype="0" conaffinity="0"/>'
                f'<geom name="b{b}_label" type="cylinder" size=".031 .02" contype="0" conaffinity="0"/>'
                "</body>"
            )
        geom_type = {"can": "cylinder", "box": "box", "stick": "capsule", "leaf": "ellipsoid", "stone": "ellipsoid"}
        dis = []
        for kind, n in DISTRACTORS.items():
            for i in range(n):
                dis.append(f'<body name="{kind}{i}" pos="0 0 -50"><geom name="{kind}{i}" type="{geom_type[kind]}"'
                           ' size=".03 .03 .03" contype="0" conaffinity="0"/></body>')
        walls = "".join(f'<body name="wall{i}" pos="0 0 -50"><geom name="wall{i}" type="box" size="3 .05 1.5"'
                        ' contype="0" conaffinity="0"/></body>' for i in range(2))
        fovy = math.degrees(2 * math.atan(HEIGHT / 2 / FY))
        return f"""<mujoco>
  <visual><headlight ambient=".3 .3 .3" diffuse=".4 .4 .4" specular="0 0 0"/>
    <quality shadowsize="2048"/><global offwidth="{WIDTH}" offheight="{HEIGHT}"/>
    <map znear="0.01" zfar="60"/></visual>
  <statistic extent="1" center="0 0 0"/>
  <asset>{sky}{''.join(tex)}</asset>
  <worldbody>
    <light name="sun" directional="true" castshadow="true" pos="0 0 10" dir="0 0 -1"/>
    <light name="fill" directional="false" castshadow="false" pos="0 0 3" dir="0 0 -1"/>
    <camera name="cam" pos="0 0 1" fovy="{fovy:.4f}"/>
    <geom name="floor" type="plane" size="40 40 .1" material="tex0" contype="0" conaffinity="0"/>
    <body name="cube" pos="0 0 -50"><geom name="cube" type="box" size=".15 .15 .15" contype="0" conaffinity="0"/></body>
    {walls}{''.join(bottles)}{''.join(dis)}
  </worldbody>
</mujoco>"""

    # ---------------------------------------------------------------- camera
    def _camera(self, rng):
        h = rng.uniform(*PARAMS["cam_height_m"])
        pitch = math.radians(rng.uniform(*PARAMS["cam_pitch_down_deg"]))
        yaw = rng.uniform(0, 2 * PI)
        roll = math.radians(rng.uniform(*PARAMS["cam_roll_deg"]))
        f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)])
        right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])  # horizontal, right of the heading
        up = np.cross(right, f)
        c, s = math.cos(roll), math.sin(roll)
        right, up = c * right + s * up, -s * right + c * up
        R = np.stack([right, up, -f], axis=1)  # MuJoCo camera: x right, y up, looks along -z
        pos = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), h])
        return pos, R, dict(height_m=h, pitch_down_deg=math.degrees(pitch), yaw_deg=math.degrees(yaw),
                            roll_deg=math.degrees(roll))

    def project(self, pts, cam_pos, R):
        """World points (N,3) -> pixels (N,2) (continuous coords, y down) and depth along the view."""
        pc = (pts - cam_pos) @ R
        depth = -pc[:, 2]
        d = np.maximum(depth, 1e-6)
        u = CX + FX * pc[:, 0] / d
        v = CY - FY * pc[:, 1] / d
        return np.stack([u, v], axis=1), depth

    def _ray_ground(self, u, v, cam_pos, R, z_plane=0.0):
        dc = np.array([(u - CX) / FX, -(v - CY) / FY, -1.0])
        dw = R @ dc
        if dw[2] >= -1e-3:
            return None
        t = (z_plane - cam_pos[2]) / dw[2]
        return cam_pos + t * dw if t > 0 else None

    # ---------------------------------------------------------------- bottle
    def _bottle_shape(self, rng):
        L = rng.uniform(*PARAMS["bottle_len_m"])
        r = rng.uniform(*PARAMS["bottle_radius_m"])
        r = min(r, L / 3.2)
        kind = rng.choice(["water", "soda", "wine", "stubby"], p=[0.45, 0.25, 0.15, 0.15])
        fb = {"water": (0.62, 0.78), "soda": (0.55, 0.7), "wine": (0.5, 0.62), "stubby": (0.6, 0.72)}[kind]
        Lb = L * rng.uniform(*fb)
        s = min(r * rng.uniform(0.5, 1.2), 0.5 * (L - Lb))
        rn = r * rng.uniform(0.28, 0.45)
        rc = rn * rng.uniform(1.05, 1.25)
        Lc = min(rng.uniform(0.01, 0.025), 0.3 * (L - Lb))
        neck0 = Lb + 0.6 * s
        neck1 = L - Lc
        if neck1 - neck0 < 0.004:
            neck0 = neck1 - 0.004
        return dict(kind=str(kind), L=L, r=r, Lb=Lb, s=s, rn=rn, rc=rc, Lc=Lc, neck0=neck0, neck1=neck1)

    def _bottle_points(self, sh):
        pts = [_circle(sh["r"], 0.0), _circle(sh["r"], sh["Lb"])]
        for phi in np.linspace(0, PI / 2, 6):
            pts.append(_circle(sh["r"] * math.cos(phi), sh["Lb"] + sh["s"] * math.sin(phi)))
        pts += [_circle(sh["rn"], sh["neck0"]), _circle(sh["rn"], sh["neck1"]),
                _circle(sh["rc"], sh["neck1"]), _circle(sh["rc"], sh["L"])]
        return np.concatenate(pts)

    def _apply_bottle(self, b, sh, pos, R, rng):
        m = self.model
        g = self.gid
        m.body_pos[self.bid(f"bottle{b}")] = pos
        m.body_quat[self.bid(f"bottle{b}")] = _quat(R)
        m.geom_size[g(f"b{b}_body")] = [sh["r"], sh["Lb"] / 2, 0]
        m.geom_pos[g(f"b{b}_body")] = [0, 0, sh["Lb"] / 2]
        m.geom_size[g(f"b{b}_shoulder")] = [sh["r"], sh["r"], sh["s"]]
        m.geom_pos[g(f"b{b}_shoulder")] = [0, 0, sh["Lb"]]
        m.geom_size[g(f"b{b}_neck")] = [sh["rn"], (sh["neck1"] - sh["neck0"]) / 2 + 0.002, 0]
        m.geom_pos[g(f"b{b}_neck")] = [0, 0, (sh["neck1"] + sh["neck0"]) / 2 - 0.002]
        m.geom_size[g(f"b{b}_cap")] = [sh["rc"], sh["Lc"] / 2, 0]
        m.geom_pos[g(f"b{b}_cap")] = [0, 0, sh["neck1"] + sh["Lc"] / 2]
        look = rng.choice(["clear", "tinted", "glass", "opaque"], p=[0.35, 0.2, 0.25, 0.2])
        if look == "clear":
            rgb = 0.75 + 0.25 * rng.random(3)
            alpha = rng.uniform(0.25, 0.55)
        elif look == "tinted":
            rgb = rng.random(3)
            alpha = rng.uniform(0.35, 0.75)
        elif look == "glass":
            rgb = np.array([[0.1, 0.35, 0.12], [0.35, 0.2, 0.05], [0.05, 0.1, 0.05], [0.6, 0.7, 0.65]][rng.integers(4)])
            rgb = np.clip(rgb * rng.uniform(0.7, 1.4), 0, 1)
            alpha = rng.uniform(0.6, 0.95)
        else:
            rgb = rng.random(3)
            alpha = 1.0
        for part in ("body", "shoulder", "neck"):
            m.geom_rgba[g(f"b{b}_{part}")] = [*rgb, alpha]
            m.geom_matid[g(f"b{b}_{part}")] = -1
        m.geom_rgba[g(f"b{b}_cap")] = [*rng.random(3), 1.0]
        if rng.random() < 0.65:
            hl = sh["Lb"] * rng.uniform(0.12, 0.35)
            zc = sh["Lb"] * rng.uniform(0.3, 0.65)
            m.geom_size[g(f"b{b}_label")] = [sh["r"] * 1.015, hl, 0]
            m.geom_pos[g(f"b{b}_label")] = [0, 0, zc]
            m.geom_rgba[g(f"b{b}_label")] = [*rng.random(3), 1.0]
            m.geom_matid[g(f"b{b}_label")] = self.floor_mats[rng.integers(N_FLOOR_TEX)] if rng.random() < 0.4 else -1
        else:
            m.geom_rgba[g(f"b{b}_label")] = [0, 0, 0, 0]
        return dict(look=str(look), alpha=float(alpha))

    @staticmethod
    def _tilt(rng) -> float:
        u = rng.random()
        if u < 0.45:
            return math.radians(90 + rng.uniform(-12, 12))
        if u < 0.65:
            return math.radians(abs(rng.uniform(-10, 10)))
        if u < 0.73:
            return math.radians(180 - abs(rng.uniform(-10, 10)))
        return math.radians(rng.uniform(0, 180))

    def _label(self, pts_w, base_w, top_w, cam_pos, R):
        """Oriented box of the projected bottle, aligned with the projected axis; None if not fully visible."""
        uv, depth = self.project(pts_w, cam_pos, R)
        if np.any(depth < 0.05):
            return None
        if uv[:, 0].min() < 0.5 or uv[:, 1].min() < 0.5 or uv[:, 0].max() > WIDTH - 0.5 or uv[:, 1].max() > HEIGHT - 0.5:
            return None
        ends, _ = self.project(np.stack([base_w, top_w]), cam_pos, R)
        d = ends[1] - ends[0]
        if np.linalg.norm(d) < 1e-6:
            d = np.array([1.0, 0.0])
        d /= np.linalg.norm(d)
        n = np.array([-d[1], d[0]])
        a, b = uv @ d, uv @ n
        la, lb = a.max() - a.min(), b.max() - b.min()
        ca, cb = (a.max() + a.min()) / 2, (b.max() + b.min()) / 2
        c = ca * d + cb * n
        theta = math.atan2(d[1], d[0])
        if la >= lb:
            w, h = la, lb
        else:
            w, h, theta = lb, la, theta + PI / 2
        theta %= PI
        return [float(c[0]), float(c[1]), float(w), float(h), float(theta)], bool(w / max(h, 1e-6) >= ANGLE_MIN_ASPECT)

    # ---------------------------------------------------------------- image
    def render(self, rng):
        """One image: returns (rgb uint8 HxWx3 after sensor effects, label dict)."""
        m = self.model
        for name in ["cube", "wall0", "wall1", "bottle0", "bottle1"] + [f"{k}{i}" for k, n in DISTRACTORS.items() for i in range(n)]:
            m.body_pos[self.bid(name)] = [0, 0, -50]
        cam_pos, R, cam = self._camera(rng)
        m.cam_pos[0] = cam_pos
        m.cam_quat[0] = _quat(R)
        m.geom_matid[self.gid("floor")] = self.floor_mats[rng.integers(N_FLOOR_TEX)]
        for i in range(N_FLOOR_TEX):
            m.mat_rgba[self.floor_mats[i]] = [*rng.uniform(0.7, 1.0, 3), 1]
        self._lights(rng)

        u = rng.random()
        n_bottles = 0 if u < PARAMS["p_no_bottle"] else (2 if u > 1 - PARAMS["p_two_bottles"] else 1)
        on_cube = n_bottles > 0 and rng.random() < PARAMS["p_on_cube"]
        boxes, valid, info, placed = [], [], [], []
        if on_cube:
            cs = rng.uniform(0.12, 0.45)
            hit = self._ray_ground(rng.uniform(80, WIDTH - 80), rng.uniform(60, HEIGHT - 40), cam_pos, R, cs)
            if hit is None or np.linalg.norm(hit[:2] - cam_pos[:2]) < 0.05:
                on_cube = False
            else:
                cube_c = hit[:2] + rng.uniform(-cs / 4, cs / 4, 2)
                m.body_pos[self.bid("cube")] = [cube_c[0], cube_c[1], cs / 2]
                m.body_quat[self.bid("cube")] = _quat(_rot_z_to(np.array([0, 0, 1.0]), rng.uniform(0, PI)))
                m.geom_size[self.gid("cube")] = [cs / 2, cs / 2, cs / 2]
                self._paint(self.gid("cube"), rng)
        for b in range(n_bottles):
            for _try in range(25):
                sh = self._bottle_shape(rng)
                tilt = self._tilt(rng)
                az = rng.uniform(0, 2 * PI)
                axis = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
                Rb = _rot_z_to(axis, rng.uniform(0, 2 * PI))
                pts = self._bottle_points(sh) @ Rb.T
                if on_cube and b == 0:
                    support = m.body_pos[self.bid("cube")][2] * 2
                    hit = np.array([*m.body_pos[self.bid("cube")][:2], support]) + np.r_[rng.uniform(-0.03, 0.03, 2), 0]
                else:
                    support = 0.0
                    hit = self._ray_ground(rng.uniform(20, WIDTH - 20), rng.uniform(20, HEIGHT - 20), cam_pos, R, 0.0)
                    if hit is None or np.linalg.norm(hit[:2] - cam_pos[:2]) > 7.0:
                        continue
                ctr = pts.mean(axis=0)
                pos = np.array([hit[0] - ctr[0], hit[1] - ctr[1], support - pts[:, 2].min()])
                if any(np.linalg.norm(pos[:2] - p[:2]) < (sh["L"] + q) * 0.6 for p, q in placed):
                    continue
                if on_cube and b > 0:
                    cp = m.body_pos[self.bid("cube")]
                    if np.all(np.abs(pos[:2] - cp[:2]) < cp[2] + sh["L"]):
                        continue
                lab = self._label(pts + pos, pos, pos + Rb[:, 2] * sh["L"], cam_pos, R)
                if lab is None:
                    continue
                look = self._apply_bottle(b, sh, pos, Rb, rng)
                boxes.append(lab[0])
                valid.append(lab[1])
                placed.append((pos, sh["L"]))
                info.append(dict(shape=sh, tilt_deg=math.degrees(tilt), on_cube=bool(on_cube and b == 0), **look))
                break
        self._distractors(rng, cam_pos, R, placed)
        self._walls(rng, cam_pos, cam)
        mujoco.mj_kinematics(m, self.data)
        mujoco.mj_camlight(m, self.data)  # camera and light poses are not part of mj_kinematics
        self.renderer.update_scene(self.data, camera=0)
        rgb = self.renderer.render()
        for b, frac in enumerate(self.visible_fractions(len(boxes))):
            info[b]["visible_frac"] = frac
        rgb, post = _sensor(rgb, rng)
        return rgb, dict(boxes=boxes, angle_valid=valid, bottles=info, camera=cam, post=post)

    def _segment_bodies(self) -> np.ndarray:
        """(H, W) body id of the frontmost geom at each pixel (-1: none), for the current poses."""
        mujoco.mj_kinematics(self.model, self.data)
        self.renderer.enable_segmentation_rendering()
        try:
            self.renderer.update_scene(self.data, camera=0)
            seg = self.renderer.render()
        finally:
            self.renderer.disable_segmentation_rendering()
        ids, kinds = seg[..., 0], seg[..., 1]
        geom = (kinds == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
        out = np.full(ids.shape, -1, dtype=np.int64)
        out[geom] = self.model.geom_bodyid[ids[geom]]
        return out

    def visible_fractions(self, n_bottles: int) -> list[float]:
        """Share of each placed bottle's silhouette not hidden by anything else in the scene.

        Placement keeps bottles inside the frame but nothing stops a wall, the cube, a distractor or the
        other bottle from standing between the camera and a bottle; such a label names pixels that show
        no bottle. Both counts are segmentation renders (opaque, so a clear bottle counts as fully
        there): the scene as drawn, and the bottle with every other body moved away. Draws nothing from
        the image's rng, so adding this left every image unchanged.
        """
        return [round(seen / alone, 4) if alone else 0.0 for seen, alone in self.silhouette_pixels(n_bottles)]

    def silhouette_pixels(self, n_bottles: int) -> list[tuple[int, int]]:
        """(pixels of bottle b in the scene as drawn, pixels of bottle b alone) for each placed bottle."""
        if n_bottles == 0:
            return []
        m = self.model
        seen = self._segment_bodies()
        saved = m.body_pos.copy()
        out = []
        try:
            for b in range(n_bottles):
                me = self.bid(f"bottle{b}")
                m.body_pos[1:] = [0, 0, -50]
                m.body_pos[me] = saved[me]
                alone = int((self._segment_bodies() == me).sum())
                m.body_pos[:] = saved
                out.append((int((seen == me).sum()), alone))
        finally:
            m.body_pos[:] = saved
            mujoco.mj_kinematics(m, self.data)
        return out

    def _paint(self, gid, rng):
        m = self.model
        if rng.random() < 0.6:
            m.geom_matid[gid] = self.floor_mats[rng.integers(N_FLOOR_TEX)]
            m.geom_rgba[gid] = [*rng.uniform(0.6, 1.0, 3), 1]
        else:
            m.geom_matid[gid] = -1
            m.geom_rgba[gid] = [*rng.random(3), 1]

    def _lights(self, rng):
        m = self.model
        el = math.radians(rng.uniform(25, 90))
        az = rng.uniform(0, 2 * PI)
        m.light_dir[0] = [-math.cos(el) * math.cos(az), -math.cos(el) * math.sin(az), -math.sin(el)]
        tint = rng.uniform(0.85, 1.0, 3)
        m.light_diffuse[0] = tint * rng.uniform(0.2, 0.9)
        m.light_ambient[0] = tint * rng.uniform(0.05, 0.35)
        m.light_castshadow[0] = rng.random() < 0.75
        m.light_pos[1] = [rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(1, 4)]
        m.light_diffuse[1] = rng.uniform(0, 0.4, 3)
        m.vis.headlight.ambient[:] = rng.uniform(0.0, 0.35)
        m.vis.headlight.diffuse[:] = rng.uniform(0.0, 0.4)

    def _distractors(self, rng, cam_pos, R, placed):
        m = self.model
        n_total = int(rng.integers(0, PARAMS["distractors_per_image"][1] + 1))
        pool = [(k, i) for k, n in DISTRACTORS.items() for i in range(n)]
        order = rng.permutation(len(pool))[:n_total]
        for idx in order:
            kind, i = pool[idx]
            name = f"{kind}{i}"
            g = self.gid(name)
            hit = self._ray_ground(rng.uniform(0, WIDTH), rng.uniform(0, HEIGHT), cam_pos, R, 0.0)
            if hit is None or np.linalg.norm(hit[:2] - cam_pos[:2]) > 8:
                continue
            yaw = rng.uniform(0, 2 * PI)
            if kind == "can":
                r, hh = rng.uniform(0.025, 0.045), rng.uniform(0.03, 0.07)
                size, up = [r, hh, 0], rng.random() < 0.5
                axis = np.array([0, 0, 1.0]) if up else np.array([math.cos(yaw), math.sin(yaw), 0])
                z = hh if up else r
                ext = max(r, hh)
            elif kind == "box":
                size = list(rng.uniform(0.02, 0.15, 3))
                axis, z, ext = np.array([0, 0, 1.0]), size[2], max(size[:2])
            elif kind == "stick":
                r, hh = rng.uniform(0.004, 0.018), rng.uniform(0.05, 0.3)
                size, axis, z, ext = [r, hh, 0], np.array([math.cos(yaw), math.sin(yaw), rng.uniform(-0.1, 0.1)]), r, hh
            elif kind == "leaf":
                a, b = rng.uniform(0.02, 0.07), rng.uniform(0.01, 0.035)
                size, axis, z, ext = [a, b, 0.002], np.array([0, 0, 1.0]), 0.003, a
            else:
                a = rng.uniform(0.015, 0.08)
                size = [a, a * rng.uniform(0.5, 1), a * rng.uniform(0.3, 0.7)]
                axis, z, ext = np.array([0, 0, 1.0]), size[2] * 0.8, a
            pos = np.array([hit[0], hit[1], z])
            if any(np.linalg.norm(pos[:2] - p[:2]) < L * 0.6 + ext + 0.03 for p, L in placed):
                continue
            cp = m.body_pos[self.bid("cube")]
            if cp[2] > 0 and np.all(np.abs(pos[:2] - cp[:2]) < cp[2] + ext):
                continue
            m.body_pos[self.bid(name)] = pos
            m.body_quat[self.bid(name)] = _quat(_rot_z_to(axis, yaw))
            m.geom_size[g] = size
            self._paint(g, rng)
            if kind == "leaf":
                m.geom_rgba[g] = [*(np.array([0.3, 0.5, 0.1]) * rng.uniform(0.4, 1.8, 3)).clip(0, 1), 1]
                m.geom_matid[g] = -1

    def _walls(self, rng, cam_pos, cam):
        m = self.model
        if cam["pitch_down_deg"] > 55 or rng.random() < 0.3:
            return
        yaw = math.radians(cam["yaw_deg"])
        for i in range(2):
            d = rng.uniform(3, 9)
            a = yaw + rng.uniform(-0.6, 0.6)
            c = cam_pos[:2] + d * np.array([math.cos(a), math.sin(a)])
            g = self.gid(f"wall{i}")
            m.geom_size[g] = [rng.uniform(1, 4), 0.05, rng.uniform(0.5, 2)]
            m.body_pos[self.bid(f"wall{i}")] = [c[0], c[1], m.geom_size[g][2]]
            m.body_quat[self.bid(f"wall{i}")] = _quat(_rot_z_to(np.array([0, 0, 1.0]), a + PI / 2))
            self._paint(g, rng)


def _sensor(rgb: np.ndarray, rng):
    """Camera effects on the rendered frame: exposure, gamma, white balance, blur, noise."""
    img = rgb.astype(np.float32) / 255
    expo = rng.uniform(0.6, 1.5)
    gamma = rng.uniform(0.7, 1.4)
    wb = rng.uniform(0.85, 1.15, 3)
    img = np.clip(img * expo * wb, 0, 1) ** gamma
    post = dict(exposure=float(expo), gamma=float(gamma), wb=[float(x) for x in wb])
    out = Image.fromarray((img * 255).astype(np.uint8))
    if rng.random() < 0.3:
        s = rng.uniform(0.3, 1.3)
        out = out.filter(ImageFilter.GaussianBlur(s))
        post["blur_sigma"] = float(s)
    arr = np.asarray(out, dtype=np.float32)
    if rng.random() < 0.2:
        n = int(rng.integers(3, 10))
        a = rng.uniform(0, PI)
        acc = np.zeros_like(arr)
        for t in np.linspace(-(n - 1) / 2, (n - 1) / 2, n):
            acc += np.roll(arr, (int(round(t * math.sin(a))), int(round(t * math.cos(a)))), axis=(0, 1))
        arr = acc / n
        post["motion_blur"] = [n, float(a)]
    sig = rng.uniform(0, 8)
    arr = arr + rng.normal(0, sig, arr.shape).astype(np.float32)
    post["noise_sigma"] = float(sig)
    return np.clip(arr, 0, 255).astype(np.uint8), post


def encode_jpeg(rgb: np.ndarray, rng) -> tuple[bytes, int]:
    q = int(rng.integers(45, 96))
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=q)
    return buf.getvalue(), q
