"""Rigid transforms as a pytree: ``Pose(R, t)`` maps points ``p ↦ R p + t``.

Convention (ARCHITECTURE.md): a relative pose maps reference-frame points to current-frame
points, both expressed in the camera frame: ``p_k = R_k p_0 + t_k``. Twists are ordered as in
the paper, ``[ω; ν]``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from kpservo._struct import pytree_dataclass
from kpservo.geometry import so3

# Every product here is spelled with precision=HIGHEST: on GPUs JAX runs float32 matmuls (and
# batched dots under vmap) in TF32 by default, ~1e-3 relative error, i.e. ~1 mm at 1 m.
_HIGHEST = jax.lax.Precision.HIGHEST


def _mm(a, b):
    return jnp.matmul(a, b, precision=_HIGHEST)


@pytree_dataclass
class Pose:
    """A rigid transform ``x ↦ R x + t``.

    Attributes:
        R: (3, 3) rotation matrix, det = +1.
        t: (3,) translation, metres.
    """

    R: jnp.ndarray
    t: jnp.ndarray

    @staticmethod
    def identity(dtype=jnp.float32) -> Pose:
        return Pose(jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype=dtype))

    @staticmethod
    def from_matrix(T: jnp.ndarray) -> Pose:
        """T: (4, 4) homogeneous matrix -> Pose."""
        assert T.shape == (4, 4), T.shape
        return Pose(T[:3, :3], T[:3, 3])

    @staticmethod
    def exp(xi: jnp.ndarray) -> Pose:
        """Pose from ``[r; t]`` with r axis-angle (radians) and t metres (not the SE(3)
        exponential: the translation is taken as is). xi: (6,) -> Pose."""
        assert xi.shape == (6,), xi.shape
        return Pose(so3.exp(xi[:3]), xi[3:])

    def as_matrix(self) -> jnp.ndarray:
        """-> (4, 4) homogeneous matrix."""
        top = jnp.concatenate([self.R, self.t[:, None]], axis=1)
        bottom = jnp.array([[0.0, 0.0, 0.0, 1.0]], dtype=self.R.dtype)
        return jnp.concatenate([top, bottom], axis=0)

    def compose(self, other: Pose) -> Pose:
        """``self ∘ other``: apply ``other`` first, then ``self``."""
        return Pose(_mm(self.R, other.R), _mm(self.R, other.t) + self.t)

    def __matmul__(self, other: Pose) -> Pose:
        return self.compose(other)

    def inverse(self) -> Pose:
        return Pose(self.R.T, -_mm(self.R.T, self.t))

    def apply(self, points: jnp.ndarray) -> jnp.ndarray:
        """points: (..., 3) metres -> (..., 3): R p + t for each point."""
        return _mm(points, self.R.T) + self.t

    def relative_to(self, reference: Pose) -> Pose:
        """The pose ``D`` with ``self = D ∘ reference`` (maps reference's image to self's)."""
        return self.compose(reference.inverse())

    def adjoint(self) -> jnp.ndarray:
        """6×6 adjoint for twists ordered ``[ω; ν]``: [[R, 0], [[t]× R, R]].

        (Lynch & Park, Modern Robotics, Def. 3.20; the paper's eq. for Ad_{QT_F}.)
        """
        zero = jnp.zeros((3, 3), dtype=self.R.dtype)
        top = jnp.concatenate([self.R, zero], axis=1)
        bottom = jnp.concatenate([_mm(so3.hat(self.t), self.R), self.R], axis=1)
        return jnp.concatenate([top, bottom], axis=0)

    def log(self) -> jnp.ndarray:
        """``[r; t]`` with r = so3.log(R) (radians), t metres -> (6,). Inverse of Pose.exp."""
        return jnp.concatenate([so3.log(self.R), self.t])


# --------------------------------------------------------------------------------------------
# NumPy float64 views of a Pose, for the shell (sims, truth, plots), where float32 JAX products
# would cost precision and a device round trip. The Pose methods above stay the jitted path.
# --------------------------------------------------------------------------------------------


def as_numpy(p: Pose) -> tuple[np.ndarray, np.ndarray]:
    """-> (R (3, 3), t (3,)) float64 NumPy arrays."""
    return np.asarray(p.R, np.float64), np.asarray(p.t, np.float64)


def compose_np(a: Pose, b: Pose) -> Pose:
    """``a ∘ b`` (apply b first) in NumPy float64."""
    Ra, ta = as_numpy(a)
    Rb, tb = as_numpy(b)
    return Pose(Ra @ Rb, Ra @ tb + ta)


def inverse_np(a: Pose) -> Pose:
    """The inverse pose in NumPy float64."""
    R, t = as_numpy(a)
    return Pose(R.T, -(R.T @ t))
