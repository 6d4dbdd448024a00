"""Augmentation inside the jitted train step, on device, deterministic in (seed, step).

``make_augment(cfg, geometry)`` returns ``augment(batch, key) -> batch``; ``jaxgest.training.steps`` calls it
at the top of the train step with ``fold_in(fold_in(state key, step), AUGMENT_KEY)``, so a
resumed run draws the same augmentations as an uninterrupted one. A stream's (B, T, F) frames
are its (M, J, D) points (``StreamGeometry.shape``, from the manifest); every op draws per sample,
the same for all its frames. Streams of a batch share the temporal crop, flip and joint drops; a 2D
stream paired with a 3D one (``StreamGeometry.pair``: the hallucination net's x2d with x3d, the
projection of the same points) gets the projection of the 3D stream's transform, one geometric
transform per sample: the 3D stream is rotated about the camera axis only (and scaled, sheared in
the image plane, translated, jittered) and the 2D stream by the same 2 x 2 block, the same x, y
translation and jitter, with the axes' signs between the two (``pair_signs``: 2D pixels run y-down,
Kinect's 3D y-up), so the 2D stream of an augmented sample is still the projection of its 3D stream.

- spatial, one D x D matrix per sample: ``rotate`` (3D: uniform +-rotate rad about each axis;
  2D: in-plane), ``scale`` (per axis, 1 +- scale), ``shear`` (off-diagonal +- shear); then
  ``flip`` (mirror x about the sample's mean and swap left/right joints with the layout's map),
  ``translate`` (+- translate per axis), ``jitter`` (Gaussian, sd jitter), ``joint_drop``
  (each point of each frame becomes undetected with probability joint_drop)
- temporal: ``crop_resize``: a random fraction in [crop_min, 1] of the valid frames, resized
  (linear) back to the sample's length, so the mask is unchanged (CTR-GCN's ``p_interval``)

Invariants: padded frames stay zero and masked; an absent point (``skeleton.present``: per point
in 2D, per body frame in 3D) stays exactly zero; a 2D stream only ever sees 2D operations. The
step then standardises with the run's normalisers (``mean_F``, ``std_F``), so the host hands the
augmenting step unstandardised training features.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxgest.training.config import OPS, AugmentConfig, AugmentError  # noqa: F401 (re-exported; JAX-free for the CLI)

SPATIAL = frozenset(OPS) - {"crop_resize"}
AUGMENT_KEY = 0xA06  # folded into the step's key: the augmentation's stream, apart from dropout's


def default_ops(dims: set[int]) -> tuple[str, ...]:
    """The default ops of a batch whose point streams have ``dims`` coordinates (3D, 2D / OpenPose)."""
    if 3 in dims:
        return ("rotate", "scale")
    if 2 in dims:
        return ("rotate", "scale", "translate", "joint_drop")
    return ()


@dataclasses.dataclass(frozen=True)
class StreamGeometry:
    """What augmenting one stream needs: its (M, J, D) points (None: not points), left-right map, normaliser."""

    shape: tuple[int, int, int] | None
    mirror: tuple[int, ...] | None
    mean_F: np.ndarray
    std_F: np.ndarray
    # a 2D stream that is the projection of a 3D stream of the batch: (that stream, the signs (s_x, s_y) of
    # its x, y against this stream's x, y); its spatial draws are then the 3D stream's, projected
    pair: tuple[str, tuple[float, float]] | None = None


def pair_signs(x2_NJ2: np.ndarray, x3_NJ3: np.ndarray, min_corr: float = 0.5) -> tuple[float, float] | None:
    """(s_x, s_y): whether a 2D stream's x and y run with (+1) or against (-1) a 3D stream's x and y, from
    the points detected in both (same frames and joints); None when either correlation is below
    ``min_corr`` in size (not the projection of each other)."""
    ok = np.any(x2_NJ2 != 0, -1) & np.any(x3_NJ3 != 0, -1)
    if ok.sum() < 3:
        return None
    a, b = x2_NJ2[ok].astype(np.float64), x3_NJ3[ok][:, :2].astype(np.float64)
    a, b = a - a.mean(0), b - b.mean(0)
    corr = (a * b).sum(0) / np.maximum(np.sqrt((a * a).sum(0) * (b * b).sum(0)), 1e-12)
    if np.any(np.abs(corr) < min_corr):
        return None
    return tuple(float(np.sign(c)) for c in corr)


def pairs(
    point_shapes: dict[str, tuple[int, int, int] | None], values: dict[str, np.ndarray], max_rows: int = 20_000
) -> dict[str, tuple[str, tuple[float, float]]]:
    """Each 2D stream's 3D partner (same bodies and joints, its projection by ``pair_signs``) among ``values``'
    (sum T, F) training features (unstandardised); at most ``max_rows`` frames are read."""
    out = {}
    for s2, shape2 in point_shapes.items():
        if shape2 is None or shape2[-1] != 2 or s2 not in values:
            continue
        for s3, shape3 in point_shapes.items():
            if shape3 is None or shape3 != (*shape2[:2], 3) or s3 not in values:
                continue
            n = min(len(values[s2]), len(values[s3]), max_rows)
            signs = pair_signs(values[s2][:n].reshape(-1, 2), values[s3][:n].reshape(-1, 3))
            if signs is not None:
                out[s2] = (s3, signs)
                break
    return out


def _materialised(tree):
    """``tree`` computed once, before its consumers: XLA may not fuse a per-sample draw into a per-point loop.

    Unrolled Threefry (``jaxgest.devices.cpu``) is elementwise, so without the barrier a (B, D) draw fused into
    the (B, T, M, J, D) loop that reads it is recomputed for every point (measured: scale alone 8 ->
    133 CPU ms per NTU batch of 64). ``jaxgest.devices.cpu.jit`` keeps optimisation barriers.
    """
    return jax.lax.optimization_barrier(tree)


def _uniform(key, shape, bound):
    return jax.random.uniform(key, shape, jnp.float32, -bound, bound)


def _rotation_BDD(key, b: int, d: int, bound: float) -> jax.Array:
    if d == 2:
        a = _uniform(key, (b,), bound)
        c, s = jnp.cos(a), jnp.sin(a)
        return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)
    a_B3 = _uniform(key, (b, 3), bound)
    c, s = jnp.cos(a_B3), jnp.sin(a_B3)
    one, zero = jnp.ones(b), jnp.zeros(b)
    rx = jnp.stack(
        [
            jnp.stack([one, zero, zero], -1),
            jnp.stack([zero, c[:, 0], -s[:, 0]], -1),
            jnp.stack([zero, s[:, 0], c[:, 0]], -1),
        ],
        -2,
    )
    ry = jnp.stack(
        [
            jnp.stack([c[:, 1], zero, s[:, 1]], -1),
            jnp.stack([zero, one, zero], -1),
            jnp.stack([-s[:, 1], zero, c[:, 1]], -1),
        ],
        -2,
    )
    rz = jnp.stack(
        [
            jnp.stack([c[:, 2], -s[:, 2], zero], -1),
            jnp.stack([s[:, 2], c[:, 2], zero], -1),
            jnp.stack([zero, zero, one], -1),
        ],
        -2,
    )
    return rz @ ry @ rx


def _normal16(key, shape: tuple[int, ...]) -> jax.Array:
    """Standard normal draws, two per 32 random bits (Box-Muller on two 16-bit uniforms; |z| < 4.8).

    Half the random bits of ``jax.random.normal`` and no inverse error function: the draws of jitter
    cover every coordinate of the batch, where the bit generation is most of the augmentation's cost.
    """
    n = int(np.prod(shape))
    bits = _materialised(jax.random.bits(key, ((n + 1) // 2,), jnp.uint32))  # each word feeds two draws
    u1 = ((bits >> 16).astype(jnp.float32) + 0.5) / 65536.0  # in (0, 1): the log is finite
    u2 = (bits & 0xFFFF).astype(jnp.float32) / 65536.0
    r, a = jnp.sqrt(-2.0 * jnp.log(u1)), 2.0 * jnp.pi * u2
    return _materialised(jnp.concatenate([r * jnp.cos(a), r * jnp.sin(a)])[:n].reshape(shape))


def _present(x_BTMJD: jax.Array, mask_BT: jax.Array) -> jax.Array:
    """(B, T, M, J): the point is there (``skeleton.present``'s rule) in a valid frame."""
    point = jnp.any(x_BTMJD != 0, axis=-1)
    if x_BTMJD.shape[-1] == 3:
        point = jnp.broadcast_to(point.any(-1, keepdims=True), point.shape)
    return point & (mask_BT[:, :, None, None] > 0)


def crop_positions(key, mask_BT: jax.Array, crop_min: float) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(i0, i1, w) (B, T): frame t of the resized crop is (1 - w) x[i0] + w x[i1]."""
    b, t = mask_BT.shape
    length = mask_BT.sum(1)
    k1, k2 = jax.random.split(key)
    frac = jax.random.uniform(k1, (b,), jnp.float32, crop_min, 1.0)
    crop = jnp.maximum(1.0, jnp.round(frac * length))
    start = jnp.floor(jax.random.uniform(k2, (b,)) * (length - crop + 1))
    pos = start[:, None] + jnp.arange(t)[None, :] * ((crop - 1) / jnp.maximum(length - 1, 1))[:, None]
    last = (start + crop - 1)[:, None]
    pos = jnp.clip(pos, 0, last)
    i0 = jnp.floor(pos)
    i1 = jnp.minimum(i0 + 1, last)
    return i0.astype(jnp.int32), i1.astype(jnp.int32), pos - i0


@dataclasses.dataclass(frozen=True)
class _Draws:
    """One stream's per-sample spatial draws: affine (B, D, D), translation (B, 1, 1, 1, D), jitter (x's shape)."""

    affine: jax.Array | None
    shift: jax.Array | None
    noise: jax.Array | None

    def projected(self, signs: tuple[float, float]) -> _Draws:
        """The draws of a 2D stream that is the projection of this 3D stream (axes' signs ``signs``)."""
        f = jnp.asarray(signs, jnp.float32)
        return _Draws(
            None if self.affine is None else f[:, None] * self.affine[:, :2, :2] * f[None, :],
            None if self.shift is None else self.shift[..., :2] * f,
            None if self.noise is None else self.noise[..., :2] * f.astype(self.noise.dtype),
        )


def _draws(keys: dict[str, jax.Array], cfg: AugmentConfig, shape: tuple[int, ...], in_plane: bool = False) -> _Draws:
    """The spatial draws for (B, T, M, J, D) points; ``in_plane``: a 3D stream with a projected 2D partner
    (rotation about the camera axis, shear within the image plane)."""
    b, d = shape[0], shape[-1]
    ops = set(cfg.ops)
    a_BDD = jnp.broadcast_to(jnp.eye(d), (b, d, d))
    if "scale" in ops:
        a_BDD = (1.0 + _uniform(keys["scale"], (b, d), cfg.scale))[:, :, None] * a_BDD
    if "shear" in ops:
        plane = (1.0 - jnp.eye(d)) if not in_plane else jnp.zeros((d, d)).at[0, 1].set(1.0).at[1, 0].set(1.0)
        off = _uniform(keys["shear"], (b, d, d), cfg.shear) * plane
        a_BDD = (jnp.eye(d) + off) @ a_BDD
    if "rotate" in ops:
        rot = _rotation_BDD(keys["rotate"], b, 2 if in_plane else d, cfg.rotate)
        if in_plane:  # about the z (camera) axis: the 2D rotation in x, y, z kept
            rot = jnp.broadcast_to(jnp.eye(d), (b, d, d)).at[:, :2, :2].set(rot)
        a_BDD = rot @ a_BDD
    affine = _materialised(a_BDD) if ops & {"scale", "shear", "rotate"} else None
    shift = _materialised(_uniform(keys["translate"], (b, 1, 1, 1, d), cfg.translate)) if "translate" in ops else None
    noise = cfg.jitter * _normal16(keys["jitter"], shape) if "jitter" in ops else None
    return _Draws(affine, shift, noise)


def _augment_points(
    x: jax.Array,
    ok: jax.Array,
    keys: dict[str, jax.Array],
    cfg: AugmentConfig,
    mirror: tuple[int, ...] | None,
    draws: _Draws,
) -> tuple[jax.Array, jax.Array]:
    """The spatial ops on (B, T, M, J, D) points and their (B, T, M, J) presence, with the stream's ``draws``."""
    b, d = x.shape[0], x.shape[-1]
    ops = set(cfg.ops)
    if draws.affine is not None:  # x_e = sum_d a[e, d] x_d, as D elementwise terms (one fused loop, no tiny matmuls)
        a = draws.affine.astype(x.dtype)[:, None, None, None]
        x = sum(x[..., k : k + 1] * a[..., k] for k in range(d))
    if "flip" in ops and mirror is not None:
        flip_B = _materialised(jax.random.bernoulli(keys["flip"], cfg.flip, (b,)))
        okf = ok[..., None].astype(x.dtype)
        cx = (x[..., :1] * okf).sum((1, 2, 3), keepdims=True) / jnp.maximum(okf.sum((1, 2, 3), keepdims=True), 1.0)
        perm = jnp.asarray(mirror)
        flipped = x.at[..., 0].set(2 * cx[..., 0] - x[..., 0])[:, :, :, perm]
        sel = flip_B[:, None, None, None]
        x = jnp.where(sel[..., None], flipped, x)
        ok = jnp.where(sel, ok[:, :, :, perm], ok)
    if draws.shift is not None:
        x = x + draws.shift.astype(x.dtype)
    if draws.noise is not None:
        x = x + draws.noise.astype(x.dtype)
    if "joint_drop" in ops:
        ok = ok & ~_materialised(jax.random.bernoulli(keys["joint_drop"], cfg.joint_drop, ok.shape))
    return x, ok


def make_augment(
    cfg: AugmentConfig, geometry: dict[str, StreamGeometry]
) -> Callable[[dict[str, Any], jax.Array], dict[str, Any]]:
    """``augment(batch, key) -> batch``: ``cfg.ops`` on every stream of ``geometry``, then its standardisation."""
    spatial = SPATIAL & set(cfg.ops)
    for name, g in geometry.items():
        if spatial and g.shape is None:
            raise AugmentError(
                f"stream {name!r} has no (M, J, D) points; it takes only crop_resize, not {sorted(spatial)}"
            )
        if "flip" in spatial and g.mirror is None:
            raise AugmentError(f"flip needs the left-right joint map of stream {name!r}'s layout (name the layout)")

    partners = {g.pair[0] for g in geometry.values() if g.pair is not None}
    for name, g in geometry.items():
        if g.pair is not None and (
            g.shape is None
            or g.shape[-1] != 2
            or g.pair[0] not in geometry
            or geometry[g.pair[0]].shape != (*g.shape[:2], 3)
        ):
            raise AugmentError(
                f"stream {name!r} is paired with {g.pair[0]!r}: a 2D stream needs a 3D stream of the "
                "same bodies and joints in the batch"
            )
    # partners first: their draws are the ones a paired 2D stream projects
    order = sorted(geometry, key=lambda s: (s not in partners, geometry[s].pair is not None))

    def augment(batch: dict[str, Any], key: jax.Array) -> dict[str, Any]:
        keys = {op: jax.random.fold_in(key, i) for i, op in enumerate(OPS)}
        mask_BT = batch["mask"]
        crop = (
            _materialised(crop_positions(keys["crop_resize"], mask_BT, cfg.crop_min))
            if "crop_resize" in cfg.ops
            else None
        )
        out = dict(batch)
        drawn: dict[str, _Draws] = {}
        for name in order:
            g = geometry[name]
            x_BTF = batch[name]
            b, t, f = x_BTF.shape
            shape = g.shape or (1, 1, f)
            x = x_BTF.reshape(b, t, *shape)
            ok = _present(x, mask_BT) if g.shape else jnp.broadcast_to(mask_BT[:, :, None, None] > 0, (b, t, 1, 1))
            if crop is not None:
                i0, i1, w = crop
                take = lambda a, i: jnp.take_along_axis(a, i.reshape(b, t, *([1] * (a.ndim - 2))), axis=1)
                w_ = w.reshape(b, t, 1, 1, 1)
                x = (1 - w_) * take(x, i0) + w_ * take(x, i1)
                ok = take(ok, i0) & (take(ok, i1) | (w.reshape(b, t, 1, 1) == 0))
                ok = ok & (mask_BT[:, :, None, None] > 0)
            if g.shape is not None:
                if g.pair is not None:
                    draws = drawn[g.pair[0]].projected(g.pair[1])
                else:
                    draws = _draws(keys, cfg, x.shape, in_plane=name in partners)
                drawn[name] = draws
                x, ok = _augment_points(x, ok, keys, cfg, g.mirror, draws)
            x = jnp.where(ok[..., None], x, 0.0).reshape(b, t, f)
            x = (x - jnp.asarray(g.mean_F)) / jnp.asarray(g.std_F)
            out[name] = jnp.where(mask_BT[:, :, None] > 0, x, 0.0).astype(x_BTF.dtype)
        return out

    return augment
