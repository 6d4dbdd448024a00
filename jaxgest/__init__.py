"""jaxgest: gesture and action recognition from skeleton keypoint sequences in JAX/Flax.

Shape alphabet used in names everywhere (``x_BTF``, ``logits_BK``, ...):
B batch, T frames, M bodies, J joints, D coordinates (2 or 3),
F = M*J*D features per frame, C channels, K classes.
"""

__version__ = "0.1.0"
