"""RGB-D rendering of a MuJoCo scene, procedural textures, and the depth-noise model.

``RGBDRenderer`` renders colour and depth in ONE OpenGL pass (``mjr_render`` then
``mjr_readPixels`` of both buffers), which halves the cost of ``mujoco.Renderer`` (that one
renders again for depth). Depth is converted from MuJoCo's reversed-Z buffer to metric
z-depth (distance along the optical axis, OpenCV ``z``), float64 on the way, float32 out.

Textures are generated from a seed with NumPy/OpenCV drawing (deterministic), encoded to PNG
in memory and handed to MuJoCo through the ``assets`` dict of ``MjModel.from_xml_string``:
no files are written.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import string
from typing import Self

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from kpservo.rgbd import RGBDFrame  # noqa: E402
from kpservo.sim.camera import LensWarp, fmt_floats  # noqa: E402
from kpservo.vision.io import read_rgb  # noqa: E402

# --------------------------------------------------------------------------------------------
# Procedural textures
# --------------------------------------------------------------------------------------------


def _value_noise(rng: np.random.Generator, size: int, octaves: int, base_cells: int) -> np.ndarray:
    """(size, size, 3) float32 in [0, 1]: sum of bicubically upsampled random grids (fBm)."""
    out = np.zeros((size, size, 3), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = base_cells * 2**o
        grid = rng.random((cells, cells, 3)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
    return np.clip(out / total, 0.0, 1.0)


def _random_colour(rng: np.random.Generator, saturated: bool) -> tuple[int, int, int]:
    if saturated:
        hsv = np.array(
            [[[rng.integers(0, 180), rng.integers(150, 256), rng.integers(60, 256)]]], np.uint8
        )
        return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])
    g = int(rng.integers(0, 256))
    return (g, g, g)


def procedural_texture(
    seed: int, size: int = 512, style: str = "body", texel_m: float = 0.0004
) -> np.ndarray:
    """A rich, non-repeating RGB texture: (size, size, 3) uint8.

    Feature sizes are physical (``texel_m`` metres per texel), so they suit the camera however
    big the texture. ``style="body"``: dense saturated shapes and glyphs, 3-20 mm across, on
    coloured fBm noise (corners and blobs at several scales, so LK, SIFT and XFeat all find
    keypoints). ``style="background"``: a dull, low-contrast granite-like pattern, 5-40 mm
    speckles, so the body stands out while the background still has texture as a real table
    does. Same seed and style, same texture (OpenCV drawing is deterministic).
    """
    if style not in ("body", "background"):
        raise ValueError(f"unknown texture style {style!r} (expected 'body' or 'background')")
    if size < 16:
        raise ValueError(f"texture size must be >= 16 px, got {size}")
    if not texel_m > 0:
        raise ValueError(f"texel_m must be positive, got {texel_m}")
    body = style == "body"
    rng = np.random.default_rng([int(seed), 0 if body else 1, 0x7E57])
    extent_m = size * texel_m
    base_cells = max(2, int(round(extent_m / (0.05 if body else 0.25))))
    base = _value_noise(rng, size, octaves=4, base_cells=base_cells)
    if body:
        img = (50 + 150 * base).astype(np.uint8)
        r_lo, r_hi, per_m2, sat_p = 0.0015, 0.010, 9000.0, 0.85
    else:
        tint = rng.uniform(0.75, 1.0, size=3).astype(np.float32)
        grey = base.mean(axis=2, keepdims=True)
        img = (70 + 90 * (0.8 * grey + 0.2 * base) * tint).astype(np.uint8)
        r_lo, r_hi, per_m2, sat_p = 0.0025, 0.02, 900.0, 0.0
    img = np.ascontiguousarray(img)
    n_shapes = int(per_m2 * extent_m**2)
    for _ in range(n_shapes):
        if body:
            colour = _random_colour(rng, saturated=rng.random() < sat_p)
        else:  # greys near the base level: low contrast
            g = int(np.clip(rng.normal(115, 35), 30, 220))
            colour = (g, int(np.clip(g + rng.normal(0, 6), 0, 255)), g)
        r = float(np.exp(rng.uniform(np.log(r_lo), np.log(r_hi)))) / texel_m
        cx, cy = (int(v) for v in rng.integers(0, size, 2))
        kind = rng.integers(0, 5) if body else rng.integers(0, 3)
        if kind == 0:
            cv2.circle(img, (cx, cy), max(1, int(r)), colour, -1, cv2.LINE_AA)
        elif kind == 1:
            axes = (max(1, int(r)), max(1, int(r * rng.uniform(0.3, 1.0))))
            angle = float(rng.uniform(0, 180))
            cv2.ellipse(img, (cx, cy), axes, angle, 0, 360, colour, -1, cv2.LINE_AA)
        elif kind == 2:
            k = int(rng.integers(3, 6))
            pts = (np.array([cx, cy]) + rng.normal(0, r, size=(k, 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], colour, cv2.LINE_AA)
        elif kind == 3:
            p2 = (int(cx + rng.normal(0, 3 * r)), int(cy + rng.normal(0, 3 * r)))
            cv2.line(img, (cx, cy), p2, colour, max(1, int(r / 3)), cv2.LINE_AA)
        else:
            text = "".join(rng.choice(list(string.ascii_letters + string.digits), 2))
            scale = max(0.3, r / 12.0)
            font = int(rng.integers(0, 8))
            cv2.putText(
                img, text, (cx, cy), font, scale, colour, max(1, int(scale * 2)), cv2.LINE_AA
            )
    return img


@functools.lru_cache(maxsize=32)
def _png_cached(seed: int, size: int, style: str, texel_m: float) -> bytes:
    ok, buf = cv2.imencode(".png", procedural_texture(seed, size, style, texel_m)[:, :, ::-1])
    assert ok
    return buf.tobytes()


def texture_png(seed: int, size: int, style: str, texel_m: float) -> bytes:
    """PNG bytes of ``procedural_texture(seed, size, style, texel_m)`` (cached per process)."""
    return _png_cached(int(seed), int(size), str(style), float(texel_m))


def mjcf_textured_mesh(
    name: str, verts: np.ndarray, faces: np.ndarray, texcoord: np.ndarray
) -> str:
    """MJCF asset lines of one flat textured mesh: its ``<texture>`` (file ``{name}.png`` among
    the model's assets), a matte ``<material>`` and the ``<mesh>`` (vertices (V, 3) metres,
    faces (F, 3) indices, texcoords (V, 2)), all three named ``name``."""
    return (
        f'<texture name="{name}" type="2d" file="{name}.png"/>\n'
        f'    <material name="{name}" texture="{name}" specular="0" shininess="0" '
        'reflectance="0"/>\n'
        f'    <mesh name="{name}" vertex="{fmt_floats(verts)}" '
        f'face="{fmt_floats(np.asarray(faces, float))}"\n'
        f'          texcoord="{fmt_floats(texcoord)}" inertia="shell"/>'
    )


def load_texture_file(path: str | os.PathLike) -> bytes:
    """PNG bytes of an image file for use as a MuJoCo texture. Raises ValueError with the path
    when the file is missing or is not a readable image."""
    try:
        rgb = read_rgb(path)
    except (FileNotFoundError, ValueError) as e:
        raise ValueError(f"texture file not found or not an image: {e}") from e
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    assert ok
    return buf.tobytes()


# --------------------------------------------------------------------------------------------
# Depth noise
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DepthNoise:
    """Depth-noise model applied to rendered metric depth (pixel level, NumPy).

    Three kinds:

    - ``"iid"``: ``z' = z (1 + sigma_rel e)``, e ~ N(0, 1) independent per pixel and frame.
    - ``"correlated"``: the same with e a Gaussian-smoothed white field (length ``corr_px``,
      renormalised to unit std), redrawn every frame. At the default 2 % this is a stress
      model, far harsher than a stereo camera (σ_d ≈ 0.66 px in disparity terms).
    - ``"stereo"``: an OAK-D-like active-stereo camera, in the disparity domain. With
      d = f b / z the disparity (f = ``focal_px``, the camera's, b = ``baseline_m``),
      d' = d + σ_d (√s e_static + √(1 − s) e_frame), z' = (1 + scale_bias) f b / d', so
      σ_z = z² σ_d / (f b). e_static and e_frame are unit-std Gaussian-smoothed fields of
      length ``corr_px``: e_static is drawn once for the camera (fixed in image coordinates,
      the per-pixel bias of a still scene that no averaging removes), e_frame anew each frame.
      Then optional subpixel quantisation of d' (``subpixel_bits`` fractional bits), flying
      pixels (within ``flying_px`` of a depth discontinuity larger than ``edge_jump_rel`` z,
      a fraction ``flying_fraction`` of the pixels takes a random blend of the nearest
      foreground and background depth) and hole blobs.

    Defaults of the stereo kind and their sources: b = 7.5 cm (OAK-D Pro datasheet);
    σ_d = 0.1 px (subpixel disparity noise of SGBM-class matchers on textured surfaces,
    0.05–0.1 px; at 640×400, f ≈ 441 px, this is σ_z ≈ 3 mm at 1 m); corr_px = 6 (census
    window 5×5–7×9 and a 3×3–7×7 median filter of the OAK-D pipeline, depthai docs); 70 %
    static / 30 % per frame (on comparable active-stereo cameras the mean of many still frames
    stays near the single-frame error); scale bias 0.5 % (inside Luxonis' "below 2 % absolute
    error below 4 m" for a median device); flying-pixel band ±3 px (half a census window);
    holes 5 % (left–right check and texture failures). Quantisation is off by default
    (depthai's subpixel mode gives 3–5 fractional bits: 1/8 px is below σ_d).

    Attributes:
        sigma_rel: iid/correlated: std as a fraction of z; 0 turns noise off.
        kind: "iid", "correlated" or "stereo".
        corr_px: correlated/stereo: smoothing length (Gaussian sigma) of the fields, pixels.
        hole_rate: fraction of pixels without a reading (set to 0), drawn as blobs of
            ``hole_px`` radius (stereo holes come in patches, not single pixels).
        hole_px: typical hole radius, pixels.
        disparity_sigma_px: stereo: σ_d, pixels.
        baseline_m: stereo: b, metres.
        focal_px: stereo: f of the depth camera, pixels (the world fills in its camera's).
        static_fraction: stereo: share s of the disparity variance fixed for the camera.
        scale_bias: stereo: static relative depth-scale error.
        flying_px: stereo: half-width of the flying-pixel band, pixels (0 = none).
        flying_fraction: stereo: share of the band's pixels that fly.
        edge_jump_rel: stereo: a depth discontinuity is a 3×3 depth range above this × z.
        subpixel_bits: stereo: fractional bits of the disparity (None: not quantised).
    """

    sigma_rel: float = 0.02
    kind: str = "iid"
    corr_px: float = 8.0
    hole_rate: float = 0.0
    hole_px: float = 3.0
    disparity_sigma_px: float = 0.1
    baseline_m: float = 0.075
    focal_px: float = 0.0
    static_fraction: float = 0.7
    scale_bias: float = 0.005
    flying_px: int = 3
    flying_fraction: float = 0.5
    edge_jump_rel: float = 0.01
    subpixel_bits: int | None = None

    def __post_init__(self) -> None:
        def bad(name, why):
            raise ValueError(f"DepthNoise.{name}={getattr(self, name)!r}: {why}")

        if self.kind not in KINDS:
            raise ValueError(f"DepthNoise.kind must be one of {KINDS}, got {self.kind!r}")
        # "not x >= 0" (rather than "x < 0") also refuses NaN.
        if not (self.sigma_rel >= 0):
            raise ValueError(f"DepthNoise.sigma_rel must be >= 0, got {self.sigma_rel}")
        if not (0 <= self.hole_rate < 1):
            raise ValueError(f"DepthNoise.hole_rate must be in [0, 1), got {self.hole_rate}")
        if self.kind in ("correlated", "stereo") and not self.corr_px > 0:
            raise ValueError(f"DepthNoise.corr_px must be > 0, got {self.corr_px}")
        if self.kind != "stereo":
            return
        if not self.disparity_sigma_px >= 0:
            bad("disparity_sigma_px", "must be >= 0")
        if not (self.baseline_m > 0 and self.focal_px > 0):
            bad("focal_px", f"stereo needs baseline_m ({self.baseline_m}) and focal_px > 0")
        for name in ("static_fraction", "flying_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                bad(name, "must lie in [0, 1]")
        if not -0.5 < self.scale_bias < 0.5:
            bad("scale_bias", "must lie in (-0.5, 0.5)")
        if not (isinstance(self.flying_px, int) and self.flying_px >= 0):
            bad("flying_px", "must be an int >= 0")
        if not self.edge_jump_rel > 0:
            bad("edge_jump_rel", "must be > 0")
        if self.subpixel_bits is not None and not 0 <= self.subpixel_bits <= 8:
            bad("subpixel_bits", "must be None or in [0, 8]")

    @property
    def stereo_sigma_z_rel_at_1m(self) -> float:
        """σ_z / z of the stereo kind at 1 m (σ_d / (f b)): for comparing with ``sigma_rel``."""
        return self.disparity_sigma_px / (self.focal_px * self.baseline_m)


KINDS = ("iid", "correlated", "stereo")


def depth_noise_of(config, focal_px: float) -> DepthNoise:
    """The ``DepthNoise`` of a world config's ``depth_*`` fields (``depth_sigma_rel``,
    ``depth_noise_kind``, …; ``depth_subpixel_bits`` where the config has it) for a camera of
    focal length ``focal_px``."""
    extra = {}
    if hasattr(config, "depth_subpixel_bits"):
        extra["subpixel_bits"] = config.depth_subpixel_bits
    return DepthNoise(
        sigma_rel=config.depth_sigma_rel,
        kind=config.depth_noise_kind,
        corr_px=config.depth_corr_px,
        hole_rate=config.depth_hole_rate,
        disparity_sigma_px=config.depth_disparity_sigma_px,
        baseline_m=config.depth_baseline_m,
        focal_px=focal_px,
        static_fraction=config.depth_static_fraction,
        scale_bias=config.depth_scale_bias,
        flying_px=config.depth_flying_px,
        **extra,
    )


def smooth_field(shape: tuple[int, int], length_px: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32 zero-mean, unit-std Gaussian-smoothed white field of length ``length_px``."""
    e = rng.standard_normal(shape, dtype=np.float32)
    e = cv2.GaussianBlur(e, (0, 0), float(length_px), borderType=cv2.BORDER_REFLECT)
    return e / max(float(e.std()), 1e-12)


def static_depth_field(
    noise: DepthNoise, shape: tuple[int, int], seed: int | np.random.Generator
) -> np.ndarray | None:
    """The stereo kind's static disparity field e_static (H, W) of one camera (None for the
    other kinds): draw it once per world, from its own seed, and pass it to every frame."""
    if noise.kind != "stereo":
        return None
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng([seed, 0x57A7])
    return smooth_field(shape, noise.corr_px, rng)


def _holes(out: np.ndarray, noise: DepthNoise, rng: np.random.Generator) -> None:
    # Blob holes: threshold a smoothed field at the quantile that gives hole_rate.
    h, w = out.shape
    f = cv2.GaussianBlur(rng.standard_normal((h, w), dtype=np.float32), (0, 0), noise.hole_px)
    out[f > np.quantile(f, 1.0 - noise.hole_rate)] = 0.0


def _stereo(
    z: np.ndarray, noise: DepthNoise, rng: np.random.Generator, static: np.ndarray | None
) -> np.ndarray:
    h, w = z.shape
    has = z > 0
    fb = np.float32(noise.focal_px * noise.baseline_m)
    d0 = np.where(has, fb / np.where(has, z, 1.0), 0.0).astype(np.float32)
    d = d0
    if noise.disparity_sigma_px > 0:
        if static is None:
            raise ValueError("the stereo depth model needs the camera's static field")
        if static.shape != (h, w):
            raise ValueError(f"static field {static.shape} does not match depth {(h, w)}")
        s = np.float32(noise.static_fraction)
        e = np.sqrt(s) * static + np.sqrt(1 - s) * smooth_field((h, w), noise.corr_px, rng)
        d = d + np.float32(noise.disparity_sigma_px) * e
    if noise.subpixel_bits is not None:
        q = np.float32(2**noise.subpixel_bits)
        d = np.round(d * q) / q
    ok = has & (d > 0)
    # z' = (1 + bias) f b / d', written as z d / d' so that a silent model returns z exactly
    ratio = np.where(ok, d0 / np.where(ok, d, 1.0), 0.0)
    out = np.float32(1 + noise.scale_bias) * z * ratio
    if noise.flying_px > 0 and noise.flying_fraction > 0:
        k3 = np.ones((3, 3), np.uint8)
        zf = np.where(has, z, 0.0).astype(np.float32)
        zbig = np.where(has, z, np.float32(np.inf)).astype(np.float32)
        edge = has & (cv2.dilate(zf, k3) - cv2.erode(zbig, k3) > noise.edge_jump_rel * z)
        if edge.any():
            r = int(noise.flying_px)
            kb = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
            band = cv2.dilate(edge.astype(np.uint8), kb).astype(bool) & ok
            zmax, zmin = cv2.dilate(zf, kb), cv2.erode(zbig, kb)
            fly = band & (rng.random((h, w), dtype=np.float32) < noise.flying_fraction)
            a = rng.random((h, w), dtype=np.float32)
            out = np.where(fly, a * zmin + (1 - a) * zmax, out)
    return out.astype(np.float32)


def apply_depth_noise(
    depth: np.ndarray,
    noise: DepthNoise,
    rng: np.random.Generator,
    static: np.ndarray | None = None,
) -> np.ndarray:
    """depth: (H, W) float32 metres (0 = no reading) -> noisy copy, (H, W) float32.

    iid/correlated: ``z' = z (1 + sigma_rel * e)``; stereo: the disparity-domain model of
    ``DepthNoise`` (``static``: the camera's field from ``static_depth_field``). Holes set to
    0; pixels without a reading stay 0.
    """
    z = np.asarray(depth, dtype=np.float32)
    h, w = z.shape
    if noise.kind == "stereo":
        out = _stereo(z, noise, rng, static)
    else:
        out = z.copy()
        if noise.sigma_rel > 0:
            e = rng.standard_normal((h, w), dtype=np.float32)
            if noise.kind == "correlated":
                e = cv2.GaussianBlur(e, (0, 0), noise.corr_px, borderType=cv2.BORDER_REFLECT)
                e /= max(float(e.std()), 1e-12)
            out = z * (1.0 + np.float32(noise.sigma_rel) * e)
    if noise.hole_rate > 0:
        _holes(out, noise, rng)
    out[~(z > 0)] = 0.0
    return out.astype(np.float32)


# --------------------------------------------------------------------------------------------
# Renderer
# --------------------------------------------------------------------------------------------


def reversed_z_to_metric(buf: np.ndarray, near: float, far: float) -> np.ndarray:
    """MuJoCo's depth buffer (reversed Z: 1 at near, 0 at far) -> z-depth, metres.

    For the perspective projection with reversed Z the buffer value is
    b = n (f - z) / (z (f - n)), hence z = f n / ((f - n) b + n) (the same inversion as
    mujoco.Renderer; OpenGL glFrustum, Khronos reference page). Computed in float64.
    """
    b = np.asarray(buf, dtype=np.float64)
    n, f = float(near), float(far)
    return (f * n / ((f - n) * b + n)).astype(np.float32)


def _gl_context(width: int, height: int):
    """An offscreen GL context for the backend named by MUJOCO_GL (default EGL), chosen here
    rather than through ``mujoco.GLContext``, which is fixed when mujoco is first imported
    (possibly before MUJOCO_GL was set)."""
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        GLContext = mujoco.GLContext
    return GLContext(width, height)


class RGBDRenderer:
    """Offscreen renderer of one MuJoCo camera: RGB and metric depth from one pass.

    Args:
        model: the MjModel (its ``vis.global_.offwidth/offheight`` must fit the image).
        width, height: image size, pixels.
        samples: multisample anti-aliasing samples for RGB (None keeps the model's setting);
            0 gives aliased, exactly rasterised edges (pixel centre inside <=> covered).

    Row 0 of every output is the top of the image (OpenGL's bottom-up rows are flipped).
    """

    def __init__(
        self, model: mujoco.MjModel, width: int, height: int, samples: int | None = None
    ) -> None:
        self._gl = None
        self._ctx = None
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"image {width}x{height} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}"
            )
        self.model = model
        self.width, self.height = int(width), int(height)
        self._scene = mujoco.MjvScene(model, maxgeom=1000)
        self._option = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._gl = _gl_context(self.width, self.height)
        self._gl.make_current()
        saved = int(model.vis.quality.offsamples)
        if samples is not None:
            model.vis.quality.offsamples = int(samples)
        try:
            self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        finally:
            model.vis.quality.offsamples = saved
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._rgb = np.empty((self.height, self.width, 3), np.uint8)
        self._depth = np.empty((self.height, self.width), np.float32)
        self.near = float(model.vis.map.znear * model.stat.extent)
        self.far = float(model.vis.map.zfar * model.stat.extent)

    def _draw(self, data: mujoco.MjData, camera_id: int, segmentation: bool) -> None:
        if self._ctx is None:
            raise RuntimeError("renderer is closed")
        self._gl.make_current()
        self._cam.fixedcamid = int(camera_id)
        mujoco.mjv_updateScene(
            self.model,
            data,
            self._option,
            None,
            self._cam,
            mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segmentation
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segmentation
        mujoco.mjr_render(self._rect, self._scene, self._ctx)

    def render(self, data: mujoco.MjData, camera_id: int) -> tuple[np.ndarray, np.ndarray]:
        """-> (rgb (H, W, 3) uint8, depth (H, W) float32 metres z-depth; 0 where nothing
        was drawn closer than the far plane)."""
        self._draw(data, camera_id, segmentation=False)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._rect, self._ctx)
        rgb = np.flipud(self._rgb).copy()
        buf = np.flipud(self._depth)
        depth = reversed_z_to_metric(buf, self.near, self.far)
        depth[buf <= 0.0] = 0.0  # far plane / nothing drawn: no reading
        return rgb, depth

    def render_segmentation(self, data: mujoco.MjData, camera_id: int) -> np.ndarray:
        """-> (H, W) int32 geom id per pixel, -1 where no geom was drawn. Exact only when the
        renderer was built with ``samples=0`` (anti-aliasing blends id colours at edges)."""
        self._draw(data, camera_id, segmentation=True)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._ctx)
        img = np.flipud(self._rgb).astype(np.int64)
        segid = img[..., 0] + img[..., 1] * 256 + img[..., 2] * 65536  # 0 = background
        lut = np.full(self._scene.ngeom + 2, -1, np.int64)
        for i in range(self._scene.ngeom):
            g = self._scene.geoms[i]
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        segid = np.where(segid < lut.size, segid, 0)
        return lut[segid].astype(np.int32)

    def close(self) -> None:
        """Free the GL resources (safe to call twice)."""
        if self._ctx is not None:
            self._ctx.free()
            self._ctx = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order varies
        try:
            self.close()
        except Exception:
            pass


class RenderedWorld:
    """Capture plumbing shared by the sim worlds (T-shape, RVR+ twin).

    A subclass sets ``config`` (``width``, ``height``, ``depth_noise()``), ``_intrinsics``,
    ``_rng`` and ``_frame_index``, and hands its compiled model to ``_load_model``. The renderer
    is created on the first capture (no GL context until a frame is asked for) and released by
    ``close``.
    """

    _renderer: RGBDRenderer | None = None
    _lens: LensWarp | None = None  # built on the first frame of a world with a lens

    def _teleport(self, q: np.ndarray, joint_range: np.ndarray, what: str) -> None:
        """Set qpos := q (checked against ``joint_range`` (n, 2)) with zero velocity and
        command, then forward kinematics. ``what`` names q's layout in the errors."""
        q = np.asarray(q, float)
        if q.shape != (len(joint_range),):
            raise ValueError(f"q ({what}) must have shape ({len(joint_range)},), got {q.shape}")
        lo, hi = joint_range[:, 0], joint_range[:, 1]
        if np.any(q < lo - 1e-12) or np.any(q > hi + 1e-12):
            raise ValueError(f"q={q} outside the joint ranges {joint_range.tolist()}")
        self.data.qpos[:] = q
        self.data.qvel[:] = 0.0
        self.data.ctrl[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def _load_model(self, model: mujoco.MjModel, body: str) -> None:
        """Take the compiled world: its data, the camera "cam", the body ``body``, the noise."""
        self.model = model
        self.data = mujoco.MjData(model)
        self.camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "cam")
        self.body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        self._renderer = None
        self._noise = self.config.depth_noise()
        self._depth_static = None  # the stereo model's static field, drawn at the first frame

    def _render_frame(self, timestamp: float, noisy: bool) -> RGBDFrame:
        """RGB and metric z-depth now (the world's depth noise unless ``noisy`` is False)."""
        if self._renderer is None:
            self._renderer = RGBDRenderer(self.model, self.config.width, self.config.height)
        rgb, depth = self._renderer.render(self.data, self.camera_id)
        if not self._intrinsics.is_pinhole:  # the lens acts before the depth sensor's noise
            if self._lens is None:
                self._lens = LensWarp(self._intrinsics)
            rgb, depth = self._lens(rgb, depth)
        if noisy:
            if self._depth_static is None:
                seed = int(getattr(self.config, "seed", 0))
                self._depth_static = static_depth_field(self._noise, depth.shape, seed)
            depth = apply_depth_noise(depth, self._noise, self._rng, self._depth_static)
        frame = RGBDFrame(rgb, depth, self._intrinsics, timestamp, self._frame_index)
        self._frame_index += 1
        return frame

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
