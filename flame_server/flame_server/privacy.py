"""Differential privacy of a FLAME run: Flower's client-side fixed clipping, and what it guarantees.

With `dp_clipping_norm` C every robot's update is clipped to L2 norm C on the robot (Flower's
`fixedclipping_mod`), and with `dp_noise_multiplier` σ the aggregator adds Gaussian noise of standard
deviation σ·C to their sum (Flower's `DifferentialPrivacyClientSideFixedClipping`, which adds σ·C/n to
the average of n). Each round is then the Gaussian mechanism on the sum, whose sensitivity to adding or
removing one robot is C: client-level differential privacy.

`epsilon` accounts for it by Rényi DP (Mironov 2017): a round costs α/(2σ²) at order α, rounds compose
by adding, and (ε, δ)-DP follows as min over α of T·α/(2σ²) + log(1/δ)/(α − 1). No amplification by
sampling is counted: the default preset samples every robot every round, and where fewer are sampled
the figure is an upper bound.
"""

from __future__ import annotations

import math

CLIENT_MOD = "train=flwr.clientapp.mod:fixedclipping_mod"  # each robot's client_mods: around its train function
DEFAULT_DELTA = 1e-5


def epsilon(noise_multiplier: float, rounds: int, delta: float = DEFAULT_DELTA) -> float:
    """ε of `rounds` releases of the Gaussian mechanism at `noise_multiplier`, at `delta`; inf without noise."""
    if rounds < 0 or not 0 < delta < 1:
        raise ValueError(f"rounds {rounds} and delta {delta}: want rounds >= 0 and 0 < delta < 1")
    if rounds == 0:
        return 0.0
    if noise_multiplier <= 0:
        return math.inf
    # The bound is convex in α, its minimum where T/(2σ²) = log(1/δ)/(α − 1)²; orders are real, so exactly:
    cost, tail = rounds / (2 * noise_multiplier**2), math.log(1 / delta)
    alpha = 1 + math.sqrt(tail / cost)
    return cost * alpha + tail / (alpha - 1)
