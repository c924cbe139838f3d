"""The sparsification benchmark: its message variants are the codec's, taken apart."""

from __future__ import annotations

import numpy as np
import torch

from benchmarks.bench_sparse import link_for
from shared.wire import CodecSpec, decode_tensor, encode_tensor
from shared.wire.codec import DROPPED_LOGIT


def message() -> torch.Tensor:
    rng = np.random.default_rng(0)
    m = rng.normal(size=(2, 5, 6, 7)).astype(np.float32)
    m[:, -1] = rng.normal(scale=3.0, size=(2, 6, 7))  # confidence logits on both sides of 0.2
    return torch.from_numpy(m)


def test_sparse_variant_is_the_sparse_codec_round_trip() -> None:
    msg = message()
    spec = CodecSpec(quant="fp32", sparse_threshold=0.2, compression="none")
    wire = np.stack([decode_tensor(*encode_tensor(m.numpy(), spec), m.shape) for m in msg])
    np.testing.assert_array_equal(link_for("sparse", 0.2)(msg).numpy(), wire)
    assert link_for("dense", 0.2) is None


def test_each_half_of_sparsification_changes_only_its_part() -> None:
    msg = message()
    sparse = link_for("sparse", 0.2)(msg)
    gone = sparse[:, -1] == DROPPED_LOGIT  # (B, H, W)
    assert 0 < int(gone.sum()) < gone.numel()
    zeroed = link_for("features_zeroed", 0.2)(msg)
    torch.testing.assert_close(zeroed[:, :-1], sparse[:, :-1])
    torch.testing.assert_close(zeroed[:, -1], msg[:, -1])
    dropped = link_for("confidence_dropped", 0.2)(msg)
    torch.testing.assert_close(dropped[:, :-1], msg[:, :-1])
    torch.testing.assert_close(dropped[:, -1], sparse[:, -1])
