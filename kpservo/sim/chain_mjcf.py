"""MJCF of the serial-chain worlds (see ``kpservo.sim.chain`` for the frames and kinematics).

Every link, the base included, is one closed box mesh whose six faces each own a separate
region of one procedural texture (an atlas, at a fixed physical texel size), so no patch of
texture repeats on a link and keypoint trackers see distinct features on every face. The
geometry of a box is written here once (``link_box``) and used both for the mesh and for the
ground truth (corners, silhouettes) in ``chain``.
"""

from __future__ import annotations

import math

import numpy as np

from kpservo.geometry.se3 import Pose
from kpservo.sim import render as _render
from kpservo.sim.camera import fmt_floats, mjcf_camera, mjcf_render_settings, mjcf_sun

# Gap between face regions of a texture atlas, metres of texture (so bilinear sampling at a
# face's edge never reads its neighbour's texels).
_ATLAS_GAP_M = 0.004
_MAX_TEXTURE_PX = 2048


def box_frame(direction: np.ndarray) -> np.ndarray:
    """(3,) link direction -> (3, 3) right-handed orthonormal columns (d, s, u), d along it."""
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    s = np.cross(helper, d)
    s /= np.linalg.norm(s)
    return np.stack([d, s, np.cross(d, s)], axis=1)


def link_box(direction, length_m: float, width_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The box of one link in its own frame: (centre (3,), axes (3, 3) columns scaled to the
    half extents, metres). It runs along ``direction`` from −width/2 behind the joint to
    ``length_m`` ahead (the next joint), with a square ``width_m`` section."""
    E = box_frame(direction)
    lo, hi = -width_m / 2, float(length_m)
    centre = E[:, 0] * (lo + hi) / 2
    return centre, E * np.array([(hi - lo) / 2, width_m / 2, width_m / 2])


def box_corners(centre: np.ndarray, half_axes: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the box ``centre + half_axes @ (±1, ±1, ±1)``."""
    signs = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], float)
    return centre + signs @ half_axes.T


def box_mesh(
    centre: np.ndarray, half_axes: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """A textured box: vertices (24, 3), faces (12, 3) counter-clockwise seen from outside,
    texcoords (24, 2) into a square atlas, and the atlas side in metres.

    Atlas layout (metres of texture, one texel size for all faces): the four long faces are
    stacked as rows (their first axis, the link direction, along the atlas width) and the two
    end caps share a fifth row, with ``_ATLAS_GAP_M`` between regions.
    """
    ext = 2 * np.linalg.norm(half_axes, axis=0)  # full extents along d, s, u
    unit = half_axes / (ext / 2)
    g = _ATLAS_GAP_M
    verts, faces, tcs, regions = [], [], [], []
    row_y = 0.0
    cap_x = 0.0
    side = 0.0
    for axis in (1, 2, 0):  # long faces first (normals ±s, ±u), then the caps (±d)
        for sign in (1.0, -1.0):
            n = sign * unit[:, axis]
            a_idx = 0 if axis != 0 else 1  # the link direction runs along the atlas width
            a = unit[:, a_idx]
            b = np.cross(n, a)  # a × b = n: corners below are counter-clockwise from outside
            b_idx = int(np.argmax(np.abs(unit.T @ b)))
            wa, wb = ext[a_idx], ext[b_idx]
            c = centre + n * ext[axis] / 2
            if axis != 0:
                x0, y0 = 0.0, row_y
                row_y += wb + g
            else:
                x0, y0 = cap_x, 4 * (max(ext[1], ext[2]) + g)
                cap_x += wa + g
            side = max(side, x0 + wa, y0 + wb)
            base = len(verts)
            for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                verts.append(c + sa * a * wa / 2 + sb * b * wb / 2)
                regions.append((x0 + (sa + 1) / 2 * wa, y0 + (sb + 1) / 2 * wb))
            faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    side += g
    tcs = np.array(regions) / side
    return np.array(verts), np.array(faces), tcs, side


def _box_inertia(mass: float, centre: np.ndarray, half_axes: np.ndarray) -> str:
    """``<inertial>`` of a uniform box (full inertia, its axes need not be the body's)."""
    ext = 2 * np.linalg.norm(half_axes, axis=0)
    unit = half_axes / (ext / 2)
    a, b, c = ext
    diag = mass / 12 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
    full = unit @ np.diag(diag) @ unit.T
    fi = [full[0, 0], full[1, 1], full[2, 2], full[0, 1], full[0, 2], full[1, 2]]
    return (
        f'<inertial pos="{fmt_floats(centre)}" mass="{mass:.9g}" fullinertia="{fmt_floats(fi)}"/>'
    )


def _link_texture(config, index: int, side_m: float) -> tuple[bytes, int]:
    px = min(_MAX_TEXTURE_PX, max(64, int(math.ceil(side_m / config.texel_m))))
    seed = int(config.seed) * 64 + index + 1  # one texture per link, none shared between links
    return _render.texture_png(seed, px, "body", side_m / px), px


def build_mjcf(config, T_W_cam: Pose, T_W_base: Pose) -> tuple[str, dict[str, bytes]]:
    """ChainConfig, camera pose T_W_cam and base pose T_W_base (on the ground plane z_W = 0)
    -> (MJCF XML string, assets dict {filename: PNG bytes}).

    Bodies ``link0`` (the base, fixed) … ``link{n}``; joints ``j1`` … ``j{n}`` (hinge or
    slide, limited), each with a velocity actuator ``v{i}``. Contacts and gravity are off.
    """
    n = config.num_joints
    assets: dict[str, bytes] = {}
    meshes, bodies_open, bodies_close = [], [], []
    # Background: a large textured quad at z_W = 0, tiled.
    half_bg = config.background_size_m / 2
    rep = config.background_size_m / config.background_tile_m
    bg_verts = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * [
        half_bg,
        half_bg,
        0.0,
    ]
    bg_tc = np.array([[0, rep], [rep, rep], [rep, 0], [0, 0]])
    bg_px = config.background_texture_px
    assets["background.png"] = _render.texture_png(
        config.seed, bg_px, "background", config.background_tile_m / bg_px
    )
    meshes.append(_render.mjcf_textured_mesh("background", bg_verts, [[0, 1, 2], [0, 2, 3]], bg_tc))
    for i in range(n + 1):
        centre, half = config.link_box(i)
        verts, faces, tc, side = box_mesh(centre, half)
        png, _ = _link_texture(config, i, side)
        assets[f"link{i}.png"] = png
        meshes.append(_render.mjcf_textured_mesh(f"link{i}", verts, faces, tc))
        geom = (
            f'<geom name="link{i}" type="mesh" mesh="link{i}" material="link{i}" '
            'contype="0" conaffinity="0"/>'
        )
        inertial = _box_inertia(config.link_mass_kg, centre, half)
        if i == 0:
            R, t = np.asarray(T_W_base.R, float), np.asarray(T_W_base.t, float)
            xy = np.concatenate([R[:, 0], R[:, 1]])
            bodies_open.append(
                f'<body name="link0" pos="{fmt_floats(t)}" xyaxes="{fmt_floats(xy)}">\n'
                f"      {inertial}\n      {geom}"
            )
        else:
            pos = config.joint_position_in_parent(i)
            axis = config.axis(i)
            kind = "hinge" if config.joint_types[i - 1] == "revolute" else "slide"
            lo, hi = config.joint_ranges[i - 1]
            bodies_open.append(
                f'<body name="link{i}" pos="{fmt_floats(pos)}">\n'
                f"      {inertial}\n"
                f'      <joint name="j{i}" type="{kind}" axis="{fmt_floats(axis)}" '
                f'limited="true" range="{lo:.9g} {hi:.9g}" armature="{config.armature:.9g}" '
                'damping="0"/>\n'
                f"      {geom}"
            )
        bodies_close.append("</body>")
    actuators = "\n    ".join(
        f'<velocity name="v{i}" joint="j{i}" kv="{config.kv:.9g}"/>' for i in range(1, n + 1)
    )
    settings = mjcf_render_settings(
        config.width, config.height, config.near_m, config.far_m, config.antialias_samples, 0
    )
    xml = f"""
<mujoco model="{config.name}">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="{config.dt_s / config.substeps:.9g}" gravity="0 0 0"
          integrator="implicitfast">
    <flag contact="disable"/>
  </option>
  {settings}
  <asset>
    {chr(10).join("    " + m for m in meshes)}
  </asset>
  <worldbody>
    {mjcf_sun(False)}
    {mjcf_camera(T_W_cam, config.fovy_deg)}
    <geom name="background" type="mesh" mesh="background" material="background"
          pos="0 0 -0.001" contype="0" conaffinity="0"/>
    {chr(10).join(bodies_open)}
    {"".join(bodies_close)}
  </worldbody>
  <actuator>
    {actuators}
  </actuator>
</mujoco>
"""
    return xml, assets
