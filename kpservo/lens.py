"""Lens distortion of the one camera type, on points: OpenCV's Brown–Conrady and fisheye models.

A raw camera pixel (u, v) and the ideal pinhole pixel of the same ray differ by the lens. Both
use the same camera matrix K (``Intrinsics.fx, fy, cx, cy``); only the normalised coordinates
``x = (u − cx) / fx``, ``y = (v − cy) / fy`` are distorted:

* ``"brown_conrady"`` (OpenCV's default and rational model; coefficients in OpenCV's order
  ``k1 k2 p1 p2 [k3 [k4 k5 k6]]``, 4, 5 or 8 of them; OpenCV's ``calib3d`` documentation,
  "Detailed description")::

      r² = x² + y²,  s = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)
      x_d = x s + 2 p1 x y + p2 (r² + 2 x²),   y_d = y s + p1 (r² + 2 y²) + 2 p2 x y

* ``"fisheye"`` (OpenCV's ``cv::fisheye``, 4 coefficients ``k1 k2 k3 k4``)::

      θ = atan(r),  θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸),  (x_d, y_d) = (θ_d / r) (x, y)

Brown–Conrady with every coefficient 0 is the identity, and then every function here returns
its input untouched (the pinhole path stays bit for bit what it was). Fisheye with zero
coefficients is not the identity (it is the equidistant projection).

Undistortion inverts the map by a fixed number of Newton steps from ``x = x_d`` (no data
dependent loop, so the cost is known): Newton converges quadratically where the map is
invertible, where OpenCV's fixed-point iteration (5 steps by default) stalls near the fold of a
strong barrel lens. A raw point the model cannot have produced (beyond the fold of the radial
polynomial, where no ray maps to it on the invertible branch, or where Newton did not converge)
comes back NaN, which every depth and pose path treats as "no keypoint".

NumPy only (float64), so sims, drivers and recordings load it without OpenCV; the tests check
it against ``cv2.undistortPoints`` and ``cv2.fisheye.undistortPoints``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from kpservo.rgbd import Intrinsics

LENS_MODELS = ("brown_conrady", "fisheye")
BROWN_CONRADY_SIZES = (0, 4, 5, 8)  # how many coefficients OpenCV's order may carry
FISHEYE_SIZES = (0, 4)
UNDISTORT_ITERATIONS = 12  # Newton steps; 6 already reach 1e-9 px on the tests' strong lenses
_CONVERGED_NORM = 1e-9  # residual |distort(x) − x_d| a converged point stays under (normalised)


@dataclasses.dataclass(frozen=True)
class Distortion:
    """A lens model and its coefficients, in OpenCV's order.

    Attributes:
        model: ``"brown_conrady"`` (``k1 k2 p1 p2 [k3 [k4 k5 k6]]``) or ``"fisheye"``
            (``k1 k2 k3 k4``).
        coeffs: the coefficients as given (dimensionless, on normalised coordinates). A
            Brown–Conrady set of zeros is stored as ``()`` so that every "no distortion"
            compares equal.
    """

    model: str = "brown_conrady"
    coeffs: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.model not in LENS_MODELS:
            raise ValueError(f"unknown lens model {self.model!r}; use one of {LENS_MODELS}")
        try:
            c = tuple(float(x) for x in self.coeffs)
        except (TypeError, ValueError) as e:
            raise ValueError(f"distortion coefficients must be numbers, got {self.coeffs!r}") from e
        sizes = BROWN_CONRADY_SIZES if self.model == "brown_conrady" else FISHEYE_SIZES
        if len(c) not in sizes:
            raise ValueError(
                f"the {self.model} model takes {' / '.join(map(str, sizes[1:]))} coefficients "
                f"(OpenCV order), got {len(c)}: {c}"
            )
        if not all(np.isfinite(c)):
            raise ValueError(f"distortion coefficients must be finite, got {c}")
        if self.model == "brown_conrady" and not any(c):
            c = ()
        object.__setattr__(self, "coeffs", c)

    @staticmethod
    def coerce(d: Distortion | Mapping | None) -> Distortion:
        """A Distortion from itself, from its ``dataclasses.asdict``/JSON form, or None (none)."""
        if d is None:
            return Distortion()
        if isinstance(d, Distortion):
            return d
        if isinstance(d, Mapping):
            unknown = set(d) - {"model", "coeffs"}
            if unknown:
                raise ValueError(f"unknown distortion fields {sorted(unknown)}")
            return Distortion(d.get("model", "brown_conrady"), tuple(d.get("coeffs", ())))
        raise ValueError(f"not a distortion: {d!r}")

    @property
    def is_identity(self) -> bool:
        """True for the pinhole (Brown–Conrady with no non-zero coefficient)."""
        return self.model == "brown_conrady" and not self.coeffs

    def padded(self) -> np.ndarray:
        """(8,) Brown–Conrady ``k1 k2 p1 p2 k3 k4 k5 k6`` or (4,) fisheye, float64."""
        n = 8 if self.model == "brown_conrady" else 4
        out = np.zeros(n, np.float64)
        out[: len(self.coeffs)] = self.coeffs
        return out

    def opencv(self) -> np.ndarray:
        """The coefficient vector as OpenCV's functions take it: (5,) or (8,) Brown–Conrady
        (``cv2.undistortPoints``, ``cv2.projectPoints``) or (4,) fisheye (``cv2.fisheye.*``)."""
        if self.model == "fisheye":
            return self.padded()
        return self.padded() if len(self.coeffs) == 8 else self.padded()[:5]


# --------------------------------------------------------------------------------------------
# Normalised coordinates
# --------------------------------------------------------------------------------------------


def _brown(xy: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Brown–Conrady at (N, 2) normalised points -> (distorted (N, 2), Jacobian (N, 2, 2),
    usable (N,) bool)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = c
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    a = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    b = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    s = a / b
    # ds/dr² by the quotient rule
    ds = (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)) * b - a * (k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2))
    ds = ds / (b * b)
    xd = x * s + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * s + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    cross = 2.0 * x * y * ds + 2.0 * p1 * x + 2.0 * p2 * y
    J = np.empty(xy.shape[:1] + (2, 2))
    J[:, 0, 0] = s + 2.0 * x * x * ds + 2.0 * p1 * y + 6.0 * p2 * x
    J[:, 0, 1] = cross
    J[:, 1, 0] = cross
    J[:, 1, 1] = s + 2.0 * y * y * ds + 6.0 * p1 * y + 2.0 * p2 * x
    ok = b > 0  # a sign change of the rational denominator is outside any calibrated lens
    return np.stack([xd, yd], axis=1), J, ok


def _fisheye_theta(theta: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """θ_d(θ) and dθ_d/dθ of OpenCV's fisheye polynomial."""
    k1, k2, k3, k4 = c
    t2 = theta * theta
    poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
    dpoly = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
    return theta * poly, dpoly


def distort_normalised(xy: np.ndarray, dist: Distortion) -> np.ndarray:
    """(N, 2) ideal normalised coordinates (x/z, y/z) -> (N, 2) distorted ones, float64."""
    xy = np.asarray(xy, np.float64)
    if dist.is_identity:
        return xy
    if dist.model == "brown_conrady":
        out, _, ok = _brown(xy, dist.padded())
        return np.where(ok[:, None], out, np.nan)
    r = np.hypot(xy[:, 0], xy[:, 1])
    theta_d, _ = _fisheye_theta(np.arctan(r), dist.padded())
    # θ_d / r → 1 as r → 0 (atan(r) ≈ r); the safe divisor keeps the unused side finite
    scale = np.where(r > 1e-12, theta_d / np.where(r > 1e-12, r, 1.0), 1.0)
    return xy * scale[:, None]


def undistort_normalised(
    xy_d: np.ndarray, dist: Distortion, iterations: int = UNDISTORT_ITERATIONS
) -> np.ndarray:
    """(N, 2) distorted normalised coordinates -> (N, 2) ideal ones (float64; NaN where the
    model has no ray on its invertible branch or Newton did not converge)."""
    xy_d = np.asarray(xy_d, np.float64)
    if dist.is_identity:
        return xy_d
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    finite = np.all(np.isfinite(xy_d), axis=1)
    target = np.where(finite[:, None], xy_d, 0.0)
    if dist.model == "brown_conrady":
        return _undistort_brown(target, dist.padded(), iterations, finite)
    return _undistort_fisheye(target, dist.padded(), iterations, finite)


def _undistort_brown(target, c, iterations, finite):
    x = target.copy()
    for _ in range(iterations):
        f, J, _ = _brown(x, c)
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        safe = np.where(np.abs(det) > 1e-12, det, 1.0)
        e = target - f
        # 2×2 solve J Δ = e by Cramer's rule; a singular J takes no step (the point fails below)
        dx = (J[:, 1, 1] * e[:, 0] - J[:, 0, 1] * e[:, 1]) / safe
        dy = (J[:, 0, 0] * e[:, 1] - J[:, 1, 0] * e[:, 0]) / safe
        step = np.where((np.abs(det) > 1e-12)[:, None], np.stack([dx, dy], 1), 0.0)
        x = np.where(np.isfinite(step), x + step, x)
    f, J, ok = _brown(x, c)
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    # det > 0: the root lies on the branch that the lens maps one to one from the centre
    ok &= finite & (det > 0) & (np.max(np.abs(f - target), axis=1) < _CONVERGED_NORM)
    return np.where(ok[:, None], x, np.nan)


def _undistort_fisheye(target, c, iterations, finite):
    theta_d = np.hypot(target[:, 0], target[:, 1])
    theta = theta_d.copy()
    for _ in range(iterations):
        f, df = _fisheye_theta(theta, c)
        step = np.where(np.abs(df) > 1e-12, (theta_d - f) / np.where(df != 0, df, 1.0), 0.0)
        theta = np.clip(theta + step, 0.0, np.pi / 2)
    f, df = _fisheye_theta(theta, c)
    ok = finite & (df > 0) & (theta < np.pi / 2 - 1e-9) & (np.abs(f - theta_d) < _CONVERGED_NORM)
    # tan θ / θ_d → 1 as θ_d → 0 (safe divisor for the unused side)
    small = theta_d < 1e-12
    scale = np.where(small, 1.0, np.tan(theta) / np.where(small, 1.0, theta_d))
    return np.where(ok[:, None], target * scale[:, None], np.nan)


# --------------------------------------------------------------------------------------------
# Pixels
# --------------------------------------------------------------------------------------------


def _check_uv(uv) -> np.ndarray:
    uv = np.asarray(uv, np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be (N, 2), got {uv.shape}")
    return uv


def distort_points(uv: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(N, 2) ideal pinhole pixels (K of ``intr``) -> (N, 2) raw pixels of its lens, float64.

    With no distortion the input comes back as it is (float64)."""
    uv = _check_uv(uv)
    if intr.distortion.is_identity:
        return uv
    f = np.array([intr.fx, intr.fy])
    c = np.array([intr.cx, intr.cy])
    return distort_normalised((uv - c) / f, intr.distortion) * f + c


def undistort_points(
    uv: np.ndarray, intr: Intrinsics, iterations: int = UNDISTORT_ITERATIONS
) -> np.ndarray:
    """(N, 2) raw pixels -> (N, 2) ideal pinhole pixels of the same rays with the same K
    (normalised, undistorted, reprojected with K), float64; NaN where the lens has no ray.

    With no distortion the input comes back as it is (float64)."""
    uv = _check_uv(uv)
    if intr.distortion.is_identity:
        return uv
    f = np.array([intr.fx, intr.fy])
    c = np.array([intr.cx, intr.cy])
    return undistort_normalised((uv - c) / f, intr.distortion, iterations) * f + c


def undistortion_map(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """For every raw pixel of a ``width × height`` image, the ideal pinhole pixel that its ray
    shows: (map_u, map_v), each (H, W) float32 (NaN where the lens has no ray).

    A pinhole rendering resampled at these maps (``cv2.remap``) is what the lens would record.
    """
    vv, uu = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    uv = undistort_points(np.stack([uu.ravel(), vv.ravel()], axis=1), intr)
    shape = (intr.height, intr.width)
    return uv[:, 0].reshape(shape).astype(np.float32), uv[:, 1].reshape(shape).astype(np.float32)
