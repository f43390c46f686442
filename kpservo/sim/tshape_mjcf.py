"""MJCF of the T-shape world (see ``kpservo.sim.tshape`` for its frames and kinematics)."""

from __future__ import annotations

import numpy as np

from kpservo.geometry.se3 import Pose
from kpservo.sim import render as _render
from kpservo.sim.camera import mjcf_camera, mjcf_render_settings, mjcf_sun


def _top_mesh(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat T mesh at z = 0 (geom placed at the top face): vertices (8, 3), faces (6, 3),
    texcoords (8, 2), from the (8, 2) outline. One texture spans the T's bounding box, so no
    patch repeats."""
    verts = np.concatenate([xy, np.zeros((8, 1))], axis=1)
    # Bar: fan over the 6 bar vertices (0, 1, 2, 5, 6, 7); stem: quad (2, 3, 4, 5). CCW from +z.
    faces = np.array([[0, 1, 2], [0, 2, 5], [0, 5, 7], [5, 6, 7], [2, 3, 4], [2, 4, 5]])
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    # v = 0 is the texture image's top row, so the image reads upright seen from +z.
    tc = np.stack([(xy[:, 0] - lo[0]) / (hi - lo)[0], (hi[1] - xy[:, 1]) / (hi - lo)[1]], axis=1)
    return verts, faces, tc


# The flat textured mesh IS the top face (z = thickness); the side boxes stop 0.3 mm below
# it so the two never z-fight.
_BOX_GAP_M = 3e-4


def build_mjcf(config, T_W_cam: Pose, outline: np.ndarray) -> tuple[str, dict[str, bytes]]:
    """TShapeConfig, T_W_cam, its (8, 2) T outline in B -> (MJCF XML string, assets dict
    {filename: PNG bytes}) of the world."""
    bw, bh = config.bar_size_m
    sw, sh = config.stem_size_m
    th = config.thickness_m
    ax, ay = config.hinge_xy_m
    verts, faces, tc = _top_mesh(outline)
    tc_span = np.ptp(outline, axis=0)  # metres covered by the top texture (x, y)
    half_bg = config.background_size_m / 2
    rep = config.background_size_m / config.background_tile_m
    bg_verts = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=float) * np.array(
        [half_bg, half_bg, 0.0]
    )
    bg_tc = np.array([[0, rep], [rep, rep], [rep, 0], [0, 0]])
    if config.top_texture is not None:
        top_png = _render.load_texture_file(config.top_texture)
    else:
        span = float(np.max(tc_span))
        top_png = _render.texture_png(
            config.seed, config.top_texture_px, "body", span / config.top_texture_px
        )
    if config.background_texture is not None:
        bg_png = _render.load_texture_file(config.background_texture)
    else:
        bg_png = _render.texture_png(
            config.seed,
            config.background_texture_px,
            "background",
            config.background_tile_m / config.background_texture_px,
        )
    assets = {"top.png": top_png, "background.png": bg_png}
    # Inertia about the hinge of two uniform slabs (parallel axis theorem), COM on the hinge.
    area_bar, area_stem = bw * bh, sw * sh
    m_bar = config.mass_kg * area_bar / (area_bar + area_stem)
    m_stem = config.mass_kg - m_bar
    c_stem = np.array([0.0, -bh / 2 - sh / 2])
    a = np.array([ax, ay])
    izz = (
        m_bar * (bw**2 + bh**2) / 12
        + m_bar * float(np.sum(a**2))
        + m_stem * (sw**2 + sh**2) / 12
        + m_stem * float(np.sum((c_stem - a) ** 2))
    )
    ixx = iyy = izz  # only rotation about z is possible; any positive values do
    hr = config.hinge_range_deg
    r = config.slide_range_m
    box_h = (th - _BOX_GAP_M) / 2
    settings = mjcf_render_settings(
        config.width,
        config.height,
        config.near_m,
        config.far_m,
        config.antialias_samples,
        4096 if config.shadows else 0,
    )
    xml = f"""
<mujoco model="tshape">
  <compiler angle="degree" inertiafromgeom="false"/>
  <option timestep="{config.timestep_s:.9g}" gravity="0 0 0" integrator="implicitfast">
    <flag contact="disable"/>
  </option>
  {settings}
  <asset>
    {_render.mjcf_textured_mesh("top", verts, faces, tc)}
    {_render.mjcf_textured_mesh("background", bg_verts, [[0, 1, 2], [0, 2, 3]], bg_tc)}
    <material name="side" rgba="0.25 0.25 0.27 1" specular="0" shininess="0"/>
  </asset>
  <worldbody>
    {mjcf_sun(config.shadows)}
    {mjcf_camera(T_W_cam, config.fovy_deg)}
    <geom name="background" type="mesh" mesh="background" material="background"
          pos="0 0 -0.001" contype="0" conaffinity="0"/>
    <body name="tshape" pos="0 0 0">
      <inertial pos="{ax:.9g} {ay:.9g} {th / 2:.9g}" mass="{config.mass_kg:.9g}"
                diaginertia="{ixx:.9g} {iyy:.9g} {izz:.9g}"/>
      <joint name="slide1" type="slide" axis="1 0 0" limited="true" range="{-r:.9g} {r:.9g}"/>
      <joint name="slide2" type="slide" axis="0 1 0" limited="true" range="{-r:.9g} {r:.9g}"/>
      <joint name="hinge" type="hinge" axis="0 0 1" pos="{ax:.9g} {ay:.9g} 0"
             limited="true" range="{-hr:.9g} {hr:.9g}"/>
      <geom name="bar" type="box" size="{bw / 2:.9g} {bh / 2:.9g} {box_h:.9g}"
            pos="0 0 {box_h:.9g}" material="side" contype="0" conaffinity="0"/>
      <geom name="stem" type="box" size="{sw / 2:.9g} {sh / 2:.9g} {box_h:.9g}"
            pos="0 {-bh / 2 - sh / 2:.9g} {box_h:.9g}" material="side" contype="0" conaffinity="0"/>
      <geom name="top" type="mesh" mesh="top" material="top" pos="0 0 {th:.9g}"
            contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="v1" joint="slide1" kv="{config.kv_slide:.9g}"/>
    <velocity name="v2" joint="slide2" kv="{config.kv_slide:.9g}"/>
    <velocity name="w" joint="hinge" kv="{config.kv_hinge:.9g}"/>
  </actuator>
</mujoco>
"""
    return xml, assets
