"""The paper's objective (Eq. 1–6): accuracy, comfort, human-likeness.

All terms are per drivelet and averaged over the batch. Predictions and targets come in
normalised units (z-scores with the training split's mean and std), shape
``[B, O, n_h, 2]`` with the last axis (steering, speed). With ``units = "physical"``
they are mapped back to degrees and km/h first.

- accuracy: ``Σ_o ℓ(ŝ_o − s_o) + λ ℓ(v̂_o − v_o)`` with ℓ = SmoothL1 or L1, on the
  0.5 s head, plus ``horizon2_weight`` times the same on the 1 s head. SmoothL1's β is
  1° of steering and 1 km/h of speed (the paper's SmoothL1 on degrees and km/h); on
  z-scores it is β / std of the channel, not 1;
- comfort: ``Σ_{o=2}^{O−1} (|ŝ_{o−1} − 2ŝ_o + ŝ_{o+1}| + λ|v̂_{o−1} − 2v̂_o + v̂_{o+1}|) / (1/f)²``
  on the 0.5 s head, f = 1 / step_s (the literal ×100 at 10 Hz);
- human-likeness: ``−log D(B̂)`` (BCE of D's logit against "human"), with D trained on
  ``BCE(D(B), 1) + BCE(D(B̂), 0)``.

Units. On z-scores, L1 and the comfort term are both the physical value divided by the
channel's std, and so is SmoothL1 when its β is scaled the same way (β_z = β / std):
``smoothl1_z(e / σ; β / σ) = smoothl1(e; β) / σ``. So, channel by channel, the ratio of
accuracy to comfort, and the meaning of ζ1, is the same as in degrees and km/h. (With
β = 1 on z-scores, 85° of steering on the demo, every error under one std would be in
SmoothL1's quadratic zone, ``0.5 e²``, while comfort stays linear: comfort would weigh
far more than ζ1 says.) What z-scoring does change is λ: λ = 1 then weighs one std of
steering like one std of speed instead of 1° like 1 km/h.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mapfeat.train.config import TrainConfig

__all__ = [
    "SMOOTHL1_BETA",
    "smooth_l1",
    "accuracy_loss",
    "comfort_loss",
    "generator_adversarial_loss",
    "discriminator_loss",
    "Objective",
]


#: SmoothL1's β in physical units: 1° of steering-wheel angle, 1 km/h of speed.
SMOOTHL1_BETA = 1.0


def smooth_l1(err: torch.Tensor, beta: torch.Tensor | float) -> torch.Tensor:
    """Elementwise SmoothL1 of ``err`` with a β per last-axis channel.

    Parameters
    ----------
    err
        Errors, ``[..., C]``.
    beta
        β (> 0), a scalar or one value per channel (``[C]``).

    Returns
    -------
    torch.Tensor
        ``0.5 e² / β`` where ``|e| < β``, else ``|e| − 0.5 β`` (torch's ``smooth_l1_loss``).
    """
    beta = torch.as_tensor(beta, dtype=err.dtype, device=err.device)
    a = err.abs()
    return torch.where(a < beta, 0.5 * a * a / beta, a - 0.5 * beta)


def accuracy_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    lam: float = 1.0,
    kind: str = "smoothl1",
    beta: torch.Tensor | float = SMOOTHL1_BETA,
) -> torch.Tensor:
    """``mean_b Σ_o ℓ(ŝ − s) + λ ℓ(v̂ − v)`` over ``[B, O, 2]`` tensors.

    Parameters
    ----------
    pred, target
        ``[B, O, 2]`` (steering, speed), in the loss's units.
    lam
        λ, the weight of speed.
    kind
        ``"smoothl1"`` or ``"l1"``.
    beta
        SmoothL1's β in the units of ``pred`` (scalar or one per channel).
    """
    if kind == "smoothl1":
        err = smooth_l1(pred - target, beta)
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
        # β of 1° / 1 km/h, in the units the loss is computed in (see the module docstring)
        self.beta = SMOOTHL1_BETA / (torch.ones(2) if self.physical else self._std)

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
        beta = self.beta.to(p.device)
        acc = accuracy_loss(p[:, :, 0], t[:, :, 0], c.lambda_speed, c.loss, beta)
        for h in range(1, self.n_h):
            acc = acc + c.horizon2_weight * accuracy_loss(
                p[:, :, h], t[:, :, h], c.lambda_speed, c.loss, beta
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
