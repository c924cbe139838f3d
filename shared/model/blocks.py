"""Small building blocks shared by the view transforms, the bottleneck and the fusion."""

from __future__ import annotations

from torch import nn


def conv_bn_relu(cin: int, cout: int | None = None, k: int = 3) -> nn.Sequential:
    """k x k conv (no bias), BN, ReLU; cout defaults to cin."""
    cout = cin if cout is None else cout
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(True)
    )
