"""jaxgest: gesture and action recognition from skeleton keypoint sequences in JAX/Flax.

Shape alphabet used in names everywhere (``x_BTF``, ``logits_BK``, ``state_S``, ...):
B batch, T frames, M bodies (persons in a sample), J joints (keypoints), D coordinates (2 or 3),
F = M*J*D features per frame, C channels, K classes, S loss-weight settings of a sweep,
P people tracked in a live stream, H hidden units, L recurrent layers, N samples.
"""

__version__ = "0.1.0"
