"""The paper's driving model (Sec. 3, 4.1): branches, fusion, two heads; and D.

Every branch maps one prediction step to a feature vector; the fused vector goes to two
regression heads (steering, speed), each with one output per horizon (0.5 s, and 1 s
when configured). Outputs are in normalised units (z-scores of the training split).

- Camera: a ResNet-style CNN (3×3 stem, stages of basic blocks, global average pool)
  runs once per frame of the drivelet (``O + k − 1`` frames); the features of a step's
  last ``k`` frames are concatenated and projected (the temporal window of the paper's
  ``D_[t−k+1, t]``).
- Route map: a small CNN (conv–BN–ReLU–maxpool stages) over the 2-channel heading-up map.
- Map features: an LSTM (20 hidden units) over the 20 × 8 values of categories 1–4 (last
  hidden state), and a fully connected net (3 × 10) over the 7 values of categories 5–6.
- :class:`Discriminator`: three linear layers (width 10) over a drivelet
  ``(ŝ_1..ŝ_O, v̂_1..v̂_O)``, one logit (human = 1).
"""

from __future__ import annotations

import torch
from torch import nn

from mapfeat.train.config import TrainConfig

__all__ = [
    "BasicBlock",
    "CameraCNN",
    "RouteMapCNN",
    "MapFeatureNet",
    "DrivingModel",
    "Discriminator",
    "build_model",
]


class BasicBlock(nn.Module):
    """ResNet basic block: two 3×3 convolutions with batch norm and a skip connection."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.skip = (
            nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
            if stride != 1 or cin != cout
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + self.skip(x))


class CameraCNN(nn.Module):
    """ResNet-style frame encoder.

    Parameters
    ----------
    in_channels
        3 (RGB) or 1 (grey).
    channels, blocks
        Channels and basic blocks per stage; every stage after the first halves the image.
    stem_stride
        Stride of the 3×3 stem.
    stem_pool
        A 2×2 max pool after the stem.
    """

    def __init__(
        self,
        in_channels: int,
        channels: tuple[int, ...],
        blocks: tuple[int, ...],
        stem_stride: int = 2,
        stem_pool: bool = True,
    ) -> None:
        super().__init__()
        stem: list[nn.Module] = [
            nn.Conv2d(in_channels, channels[0], 3, stem_stride, 1, bias=False),
            nn.BatchNorm2d(channels[0]),
            nn.ReLU(inplace=True),
        ]
        if stem_pool:
            stem.append(nn.MaxPool2d(2))
        self.stem = nn.Sequential(*stem)
        layers: list[nn.Module] = []
        cin = channels[0]
        for i, (c, n) in enumerate(zip(channels, blocks, strict=True)):
            for b in range(n):
                layers.append(BasicBlock(cin, c, stride=2 if (b == 0 and i > 0) else 1))
                cin = c
        self.stages = nn.Sequential(*layers)
        self.out_dim = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """float[N, C, H, W] in [0, 1] → float[N, out_dim]."""
        return self.stages(self.stem(x)).mean(dim=(2, 3))


class RouteMapCNN(nn.Module):
    """Small CNN over the rendered route map (2 channels)."""

    def __init__(self, channels: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        cin = 2
        for c in channels:
            layers += [
                nn.Conv2d(cin, c, 3, 1, 1, bias=False),
                nn.BatchNorm2d(c),
                nn.ReLU(inplace=True),
                nn.MaxPool2d(2),
            ]
            cin = c
        self.net = nn.Sequential(*layers)
        self.out_dim = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """float[N, 2, R, R] in [0, 1] → float[N, out_dim]."""
        return self.net(x).amax(dim=(2, 3))


class MapFeatureNet(nn.Module):
    """LSTM over categories 1–4 history plus FC over categories 5–6."""

    def __init__(self, lstm_hidden: int = 20, fc_width: int = 10, fc_layers: int = 3) -> None:
        super().__init__()
        self.lstm = nn.LSTM(8, lstm_hidden, batch_first=True)
        layers: list[nn.Module] = []
        cin = 7
        for _ in range(fc_layers):
            layers += [nn.Linear(cin, fc_width), nn.ReLU(inplace=True)]
            cin = fc_width
        self.fc = nn.Sequential(*layers)
        self.out_dim = lstm_hidden + fc_width

    def forward(self, map14: torch.Tensor, map56: torch.Tensor) -> torch.Tensor:
        """float[N, 20, 8] and float[N, 7] → float[N, out_dim]."""
        _, (h, _) = self.lstm(map14)
        return torch.cat([h[-1], self.fc(map56)], dim=1)


class DrivingModel(nn.Module):
    """The generator G: branches → fusion → steering and speed heads.

    Parameters
    ----------
    config
        Training config (branches, sizes, k, horizons).
    """

    def __init__(self, config: TrainConfig) -> None:
        super().__init__()
        d, m = config.data, config.model
        self.k = d.frames_per_step
        self.n_h = len(d.horizons)
        dims = 0
        self.camera = self.camera_proj = None
        self.route = self.mapnet = None
        if m.camera:
            self.camera = CameraCNN(
                1 if d.grayscale else 3,
                m.cnn_channels,
                m.cnn_blocks,
                m.cnn_stem_stride,
                m.cnn_stem_pool,
            )
            self.camera_proj = nn.Sequential(
                nn.Linear(self.camera.out_dim * self.k, m.fusion_width), nn.ReLU(inplace=True)
            )
            dims += m.fusion_width
        if m.route_map:
            self.route = RouteMapCNN(m.route_channels)
            dims += self.route.out_dim
        if m.map_features:
            self.mapnet = MapFeatureNet(m.lstm_hidden, m.fc_width, m.fc_layers)
            dims += self.mapnet.out_dim
        self.fusion = nn.Sequential(
            nn.Linear(dims, m.fusion_width), nn.ReLU(inplace=True), nn.Dropout(m.dropout)
        )
        self.head_steering = nn.Sequential(
            nn.Linear(m.fusion_width, m.fusion_width // 2 or 1),
            nn.ReLU(inplace=True),
            nn.Linear(m.fusion_width // 2 or 1, self.n_h),
        )
        self.head_speed = nn.Sequential(
            nn.Linear(m.fusion_width, m.fusion_width // 2 or 1),
            nn.ReLU(inplace=True),
            nn.Linear(m.fusion_width // 2 or 1, self.n_h),
        )

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Predict a batch of drivelets.

        Parameters
        ----------
        batch
            The tensors of :class:`~mapfeat.train.data.DriveletDataset` (any drivelet
            length O; ``frames`` has O + k − 1 frames).

        Returns
        -------
        torch.Tensor
            float[B, O, n_h, 2]: normalised (steering, speed) per step and horizon.
        """
        feats = []
        b = o = None
        if self.camera is not None:
            fr = batch["frames"]
            b, nf = fr.shape[:2]
            o = nf - self.k + 1
            x = fr.reshape(b * nf, *fr.shape[2:]).float().div_(255.0)
            f = self.camera(x).reshape(b, nf, -1)
            # window of the last k frames for each of the O steps: [B, O, k, C]
            win = f.unfold(1, self.k, 1).permute(0, 1, 3, 2)
            feats.append(self.camera_proj(win.reshape(b, o, -1)))
        if self.route is not None:
            rm = batch["routemap"]
            b, o = rm.shape[:2]
            x = rm.reshape(b * o, *rm.shape[2:]).float().div_(255.0)
            feats.append(self.route(x).reshape(b, o, -1))
        if self.mapnet is not None:
            m14, m56 = batch["map14"], batch["map56"]
            b, o = m14.shape[:2]
            f = self.mapnet(m14.reshape(b * o, *m14.shape[2:]), m56.reshape(b * o, -1))
            feats.append(f.reshape(b, o, -1))
        z = self.fusion(torch.cat(feats, dim=-1))
        return torch.stack([self.head_steering(z), self.head_speed(z)], dim=-1)


class Discriminator(nn.Module):
    """D: three fully connected layers (width 10) over a drivelet, one logit (human = 1).

    Parameters
    ----------
    steps
        O, the drivelet length; the input is ``(s_1..s_O, v_1..v_O)``, 2·O values.
    width
        Hidden width.
    """

    def __init__(self, steps: int, width: int = 10) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(2 * steps, width),
            nn.LeakyReLU(0.2),
            nn.Linear(width, width),
            nn.LeakyReLU(0.2),
            nn.Linear(width, 1),
        )

    def forward(self, drivelet: torch.Tensor) -> torch.Tensor:
        """float[B, O, 2] (steering, speed) → float[B] logits."""
        x = drivelet.transpose(1, 2).reshape(drivelet.shape[0], -1)
        return self.net(x).squeeze(-1)


def build_model(config: TrainConfig) -> tuple[DrivingModel, Discriminator | None]:
    """The generator and, when ``objective.human_like`` is on, the discriminator."""
    g = DrivingModel(config)
    disc = (
        Discriminator(config.data.drivelet_steps, config.objective.d_width)
        if config.objective.human_like
        else None
    )
    return g, disc
