"""Quick GPU probe: versions, MJX step, batched RANSAC-KU timing (device sanity check)."""

import time

import jax
import jax.numpy as jnp
import numpy as np

print("jax", jax.__version__, jax.devices())
import mujoco  # noqa: E402
from mujoco import mjx  # noqa: E402

print("mujoco", mujoco.__version__)
from kpservo.geometry import ransac_kabsch, so3  # noqa: E402

B, N, H = 4096, 256, 128
rng = np.random.default_rng(0)
P = rng.normal(size=(B, N, 3)).astype(np.float32) * 0.1 + np.array([0, 0, 1], np.float32)
R = np.stack([np.asarray(so3.exp(jnp.asarray(rng.normal(size=3) * 0.3, jnp.float32))) for _ in range(8)])
Q = np.einsum("ij,bnj->bni", R[0], P) + 0.01
Q[:, : N // 3] += rng.normal(size=(B, N // 3, 3)).astype(np.float32) * 0.1
valid = np.ones((B, N), bool)
keys = jax.random.split(jax.random.key(0), B)
fn = jax.jit(jax.vmap(lambda k, p, q, v: ransac_kabsch(k, p, q, v, num_hypotheses=H, threshold=0.01)))
P, Q, valid = jax.device_put(P), jax.device_put(Q), jax.device_put(valid)
out = fn(keys, P, Q, valid)
jax.block_until_ready(out)
ts = []
for _ in range(20):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(keys, P, Q, valid))
    ts.append(time.perf_counter() - t0)
print(f"ransac batched {B}x{N}x{H}: median {1e3 * np.median(ts):.2f} ms, ok {float(out.ok.mean()):.3f}")
m = mujoco.MjModel.from_xml_string(
    '<mujoco><worldbody><body><joint type="slide"/><geom size=".1"/></body></worldbody></mujoco>'
)
mx = mjx.put_model(m)
d = jax.vmap(lambda _: mjx.make_data(mx))(jnp.arange(1024))
step = jax.jit(jax.vmap(mjx.step, in_axes=(None, 0)))
d = step(mx, d)
jax.block_until_ready(d)
t0 = time.perf_counter()
for _ in range(100):
    d = step(mx, d)
jax.block_until_ready(d)
print(f"mjx 1024 worlds: {100 * 1024 / (time.perf_counter() - t0):.3g} steps/s")
