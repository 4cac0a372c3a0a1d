"""The paper's objective (Eq. 1–6): accuracy, comfort, human-likeness.

All terms are per drivelet and averaged over the batch. Predictions and targets come in
normalised units (z-scores with the training split's mean and std), shape
``[B, O, n_h, 2]`` with the last axis (steering, speed). With ``units = "physical"``
they are mapped back to degrees and km/h first.

- accuracy: ``Σ_o ℓ(ŝ_o − s_o) + λ ℓ(v̂_o − v_o)`` with ℓ = SmoothL1 (β = 1) or L1, on the
  0.5 s head, plus ``horizon2_weight`` times the same on the 1 s head;
- comfort: ``Σ_{o=2}^{O−1} (|ŝ_{o−1} − 2ŝ_o + ŝ_{o+1}| + λ|v̂_{o−1} − 2v̂_o + v̂_{o+1}|) / (1/f)²``
  on the 0.5 s head, f = 1 / step_s (the literal ×100 at 10 Hz);
- human-likeness: ``−log D(B̂)`` (BCE of D's logit against "human"), with D trained on
  ``BCE(D(B), 1) + BCE(D(B̂), 0)``.

Because accuracy and comfort are both linear in the values, z-scoring divides both by
the same std per channel: ζ1 keeps the paper's balance between them channel by channel,
while λ = 1 then weighs steering and speed by their spread (1 std of steering ≙ 1 std of
speed) instead of 1° ≙ 1 km/h.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mapfeat.train.config import TrainConfig

__all__ = [
    "accuracy_loss",
    "comfort_loss",
    "generator_adversarial_loss",
    "discriminator_loss",
    "Objective",
]


def accuracy_loss(
    pred: torch.Tensor, target: torch.Tensor, lam: float = 1.0, kind: str = "smoothl1"
) -> torch.Tensor:
    """``mean_b Σ_o ℓ(ŝ − s) + λ ℓ(v̂ − v)`` over ``[B, O, 2]`` tensors."""
    if kind == "smoothl1":
        err = F.smooth_l1_loss(pred, target, reduction="none", beta=1.0)
    else:
        err = (pred - target).abs()
    per = err[..., 0] + lam * err[..., 1]
    return per.sum(dim=1).mean()


def comfort_loss(pred: torch.Tensor, lam: float = 1.0, f_hz: float = 10.0) -> torch.Tensor:
    """``mean_b Σ_{o=2}^{O−1} (|Δ²ŝ_o| + λ|Δ²v̂_o|) / (1/f)²`` over a ``[B, O, 2]`` tensor."""
    d2 = pred[:, :-2] - 2.0 * pred[:, 1:-1] + pred[:, 2:]
    per = d2[..., 0].abs() + lam * d2[..., 1].abs()
    return per.sum(dim=1).mean() * (f_hz**2)


def generator_adversarial_loss(d_logits_fake: torch.Tensor) -> torch.Tensor:
    """``−log D(B̂)``: BCE of D's logits on model drivelets against the label human (1)."""
    return F.binary_cross_entropy_with_logits(d_logits_fake, torch.ones_like(d_logits_fake))


def discriminator_loss(d_logits_real: torch.Tensor, d_logits_fake: torch.Tensor) -> torch.Tensor:
    """BCE of D: human drivelets labelled 1, model drivelets 0."""
    real = F.binary_cross_entropy_with_logits(d_logits_real, torch.ones_like(d_logits_real))
    fake = F.binary_cross_entropy_with_logits(d_logits_fake, torch.zeros_like(d_logits_fake))
    return real + fake


class Objective:
    """The configured objective over normalised ``[B, O, n_h, 2]`` predictions.

    Parameters
    ----------
    config
        Training config (objective weights, horizons, step).
    norm
        Target normalisation (used with ``units = "physical"``).
    """

    def __init__(self, config: TrainConfig, norm: dict) -> None:
        self.cfg = config.objective
        self.f_hz = 1.0 / config.data.step_s
        self.n_h = len(config.data.horizons)
        self.physical = self.cfg.units == "physical"
        self._std = torch.tensor(
            [norm["steering_deg"]["std"], norm["speed_kmh"]["std"]], dtype=torch.float32
        )
        self._mean = torch.tensor(
            [norm["steering_deg"]["mean"], norm["speed_kmh"]["mean"]], dtype=torch.float32
        )

    def units(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised values → the loss's units."""
        if not self.physical:
            return x
        return x * self._std.to(x.device) + self._mean.to(x.device)

    def drivelet(self, pred: torch.Tensor) -> torch.Tensor:
        """The 0.5 s head as ``[B, O, 2]``, the drivelet B̂ that comfort and D see."""
        return pred[:, :, 0, :]

    def generator_terms(
        self, pred: torch.Tensor, target: torch.Tensor, disc=None
    ) -> dict[str, torch.Tensor]:
        """Loss terms of G: ``accuracy``, ``comfort``, ``human`` and their weighted ``total``."""
        c = self.cfg
        p, t = self.units(pred), self.units(target)
        acc = accuracy_loss(p[:, :, 0], t[:, :, 0], c.lambda_speed, c.loss)
        for h in range(1, self.n_h):
            acc = acc + c.horizon2_weight * accuracy_loss(
                p[:, :, h], t[:, :, h], c.lambda_speed, c.loss
            )
        terms = {"accuracy": acc}
        total = acc
        if c.comfort:
            com = comfort_loss(self.drivelet(p), c.lambda_speed, self.f_hz)
            terms["comfort"] = com
            total = total + c.zeta1 * com
        if c.human_like and disc is not None:
            hum = generator_adversarial_loss(disc(self.drivelet(pred)))
            terms["human"] = hum
            total = total + c.zeta2 * hum
        terms["total"] = total
        return terms

    def discriminator_terms(self, pred: torch.Tensor, target: torch.Tensor, disc) -> torch.Tensor:
        """D's BCE on the human drivelets B (targets) and the model's B̂ (detached)."""
        real = disc(self.drivelet(target))
        fake = disc(self.drivelet(pred.detach()))
        return discriminator_loss(real, fake)
