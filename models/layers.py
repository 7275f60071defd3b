"""Building blocks of the paper's networks: ConvLSTM cell (with dilation), encoder, decoder.

Every block is stateless: recurrent state goes in and comes out as plain tensors, so that the
step modules built from them export to ONNX with the state as graph inputs and outputs.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class ConvLSTMCell(nn.Module):
    """ConvLSTM (Shi et al. 2015) without peepholes: one convolution over ``[x, h]`` gives the
    input, forget, output gates and the candidate. ``dilation`` widens the receptive field
    without changing the spatial size ("same" padding)."""

    def __init__(self, in_channels: int, hidden_channels: int, kernel_size: int = 3,
                 dilation: int = 1) -> None:
        super().__init__()
        self.hidden_channels = hidden_channels
        self.conv = nn.Conv2d(in_channels + hidden_channels, 4 * hidden_channels, kernel_size,
                              padding=dilation * (kernel_size // 2), dilation=dilation)
        # A forget-gate bias of 1 keeps the cell state alive early in training.
        with torch.no_grad():
            self.conv.bias.zero_()
            self.conv.bias[hidden_channels:2 * hidden_channels].fill_(1.0)

    def forward(self, x: Tensor, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        i, f, o, g = torch.chunk(self.conv(torch.cat([x, h], dim=1)), 4, dim=1)
        c_new = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h_new = torch.sigmoid(o) * torch.tanh(c_new)
        return h_new, c_new


class Encoder(nn.Module):
    """Two conv + ReLU + 2x2 max-pool layers: ``(N, n, H, W) -> (N, channels[-1], H/4, W/4)``."""

    def __init__(self, in_channels: int, channels: tuple[int, int], kernel_size: int = 3) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_channels
        for c in channels:
            layers += [nn.Conv2d(prev, c, kernel_size, padding=kernel_size // 2),
                       nn.ReLU(inplace=True), nn.MaxPool2d(2)]
            prev = c
        self.layers = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(x)


class Decoder(nn.Module):
    """Two stride-2 transposed convolutions back to full size: ``(N, in, H/4, W/4) ->
    (N, out, H, W)``, ReLU between them and a linear last layer (the caller adds tanh or reads
    logits)."""

    def __init__(self, in_channels: int, hidden_channels: int, out_channels: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.ConvTranspose2d(in_channels, hidden_channels, 4, stride=2, padding=1),
            nn.ReLU(inplace=True),
            nn.ConvTranspose2d(hidden_channels, out_channels, 4, stride=2, padding=1),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(x)


class SkipDecoder(nn.Module):
    """:class:`Decoder` with a full-resolution skip: ``(N, in, H/4, W/4), (N, s, H, W) ->
    (N, out, H, W)``. Both upsamplings keep ``hidden_channels``; the skip tensor is stacked on
    and two 3x3 convolutions (ReLU between) read the two together, so the output can follow
    the skip's cells while the coarse path says where."""

    def __init__(self, in_channels: int, hidden_channels: int, skip_channels: int,
                 out_channels: int) -> None:
        super().__init__()
        self.up = nn.Sequential(
            nn.ConvTranspose2d(in_channels, hidden_channels, 4, stride=2, padding=1),
            nn.ReLU(inplace=True),
            nn.ConvTranspose2d(hidden_channels, hidden_channels, 4, stride=2, padding=1),
            nn.ReLU(inplace=True),
        )
        self.refine = nn.Sequential(
            nn.Conv2d(hidden_channels + skip_channels, hidden_channels, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden_channels, out_channels, 3, padding=1),
        )

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        return self.refine(torch.cat([self.up(x), skip], dim=1))


class CoreRNN(nn.Module):
    """A stack of ConvLSTM layers; layer k has dilation ``dilations[k]``. State is the flat
    tuple ``(h_0, c_0, h_1, c_1, ...)``."""

    def __init__(self, in_channels: int, hidden_channels: int, dilations: tuple[int, ...],
                 kernel_size: int = 3) -> None:
        super().__init__()
        self.hidden_channels = hidden_channels
        self.cells = nn.ModuleList(
            ConvLSTMCell(in_channels if k == 0 else hidden_channels, hidden_channels,
                         kernel_size, d)
            for k, d in enumerate(dilations))

    def forward(self, x: Tensor, state: tuple[Tensor, ...]) -> tuple[Tensor, tuple[Tensor, ...]]:
        new_state: list[Tensor] = []
        for k, cell in enumerate(self.cells):
            x, c = cell(x, state[2 * k], state[2 * k + 1])
            new_state += [x, c]
        return x, tuple(new_state)
