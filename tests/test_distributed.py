"""Data-parallel training: two CPU processes under torchrun (gloo) against one process."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
import yaml

from shared.checkpoint import read_checkpoint, read_payload
from shared.training.config import TrainConfig, load_run_config
from shared.training.distributed import GlobalBatchSampler, World, micro_batching, scaled_lr
from shared.training.train import train

TORCHRUN = Path(sys.executable).with_name("torchrun")
V2I = Path(sys.executable).with_name("v2i")
# A run with no random draws in the model (no dropout, no sparsified link, the RSU always
# there), so that the processes' own random streams cannot tell two runs apart.
SETTINGS = {
    "network": {
        "image_size": [64, 96],
        "ego_bev": {"front": 30, "rear": 30, "left": 15, "right": 15, "resolution": 2.0},
        "rsu_bev": {"front": 40, "rear": 40, "left": 40, "right": 40, "resolution": 4.0},
        "backbone": {"channels": 16},
        "decoder": {"instances": 4, "points": 4, "layers": 2, "ffn": 32, "heads": 2, "dropout": 0.0},
    },
    "train": {"mode": "vi", "epochs": 4, "batch_size": 4, "warmup_steps": 2},
}
# float32 sums in another order (gloo's all-reduce, the accumulated micro-batches): gradients
# agree to 4e-7 and weights after 3-4 Adam steps to 1e-5; a wrong split or loss scale is 1e-3
WEIGHTS_ATOL, LOSS_RTOL = 1e-5, 1e-5


def torchrun(args: list[str], processes: int = 2) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    launch = [str(TORCHRUN), "--standalone", f"--nproc_per_node={processes}", "--no-python"]
    command = [*launch, str(V2I), "train"]
    done = subprocess.run(
        command + args, capture_output=True, text=True, timeout=300, env=env, cwd=Path(__file__).parents[1]
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def zero_gradient(key: str) -> bool:
    """The FPN output convolutions' biases: in exact arithmetic their gradient is 0 (the mixing
    convolution's batch norm takes away any per-channel constant), so Adam steps on float noise,
    up to lr per step, and the two runs' noise differs."""
    return key.startswith("backbone.fpn.layer_blocks.") and key.endswith(".bias")


def assert_same_run(a: Path, b: Path, steps: int) -> None:
    wa, wb = read_checkpoint(a).weights, read_checkpoint(b).weights
    lr = load_run_config("tiny").train.lr
    for key in wa:
        if "running_" in key or "num_batches" in key:
            continue  # batch norm's running statistics: each process's own micro-batches
        atol = steps * lr if zero_gradient(key) else WEIGHTS_ATOL
        torch.testing.assert_close(wa[key], wb[key], atol=atol, rtol=0, msg=f"{key} differs")
    la, lb = read_checkpoint(a).meta["loss_history"], read_checkpoint(b).meta["loss_history"]
    assert [h["step"] for h in la] == [h["step"] for h in lb] and la
    for ha, hb in zip(la, lb, strict=True):
        for key in ha:
            assert ha[key] == pytest.approx(hb[key], rel=LOSS_RTOL, abs=1e-3), key  # logged to 3 decimals


@pytest.fixture
def one_thread() -> Iterator[None]:
    """The reference run on one thread, as torchrun runs each process: oneDNN's convolution
    gradients differ by about 1e-3 (relative) between 1 and 2 threads, more than DDP's own error."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def settings_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ddp") / "settings.yaml"
    path.write_text(yaml.safe_dump(SETTINGS))
    return path


def test_two_processes_train_what_one_process_trains(
    small_dataset: Path, settings_file: Path, tmp_path: Path, one_thread: None
) -> None:
    torchrun(
        [
            "--data",
            str(small_dataset),
            "--out",
            str(tmp_path / "ddp"),
            "--config",
            str(settings_file),
            "--max-steps",
            "3",
        ]
    )
    # one process, the same global batches of 4 in the two micro-batches of 2 the processes ran
    one = load_run_config("tiny", settings_file, {"train": {"micro_batch": 2}})
    single = train(one, small_dataset, tmp_path / "one", max_steps=3, progress=False)
    assert_same_run(tmp_path / "ddp" / "model.pt", single, steps=3)
    meta = read_checkpoint(tmp_path / "ddp" / "model.pt").meta
    assert meta["processes"] == 2 and meta["steps"] == 3
    assert read_payload(tmp_path / "ddp" / "last.pt")["world_size"] == 2


def test_a_run_resumes_exactly_on_another_number_of_processes(
    small_dataset: Path, settings_file: Path, tmp_path: Path, one_thread: None
) -> None:
    one = load_run_config("tiny", settings_file, {"train": {"micro_batch": 2}})
    straight = train(one, small_dataset, tmp_path / "straight", max_steps=4, progress=False)
    assert train(one, small_dataset, tmp_path / "moved", max_steps=4, stop_after=2, progress=False) is None
    done = torchrun(["--data", str(small_dataset), "--out", str(tmp_path / "moved"), "--resume"])
    assert "resumed on 2 processes, the run was on 1" in done.stderr
    assert_same_run(tmp_path / "moved" / "model.pt", straight, steps=4)


def test_each_process_takes_its_own_contiguous_share_of_every_global_batch() -> None:
    batches = [list(range(8)), list(range(8, 16))]
    shares = [list(GlobalBatchSampler(batches, World(r, 2), micro=2, accumulate=2)) for r in range(2)]
    assert shares[0] == [[0, 1], [2, 3], [8, 9], [10, 11]]
    assert shares[1] == [[4, 5], [6, 7], [12, 13], [14, 15]]
    # one process accumulating 4 runs the same micro-batches, rank 0's then rank 1's of each step
    alone = list(GlobalBatchSampler(batches, World(), micro=2, accumulate=4))
    assert alone == shares[0][:2] + shares[1][:2] + shares[0][2:] + shares[1][2:]


def test_a_global_batch_that_does_not_split_is_refused() -> None:
    assert micro_batching(TrainConfig(batch_size=8, micro_batch=2), World(0, 2)) == (2, 2)
    assert micro_batching(TrainConfig(batch_size=8), World(0, 4)) == (2, 1)
    with pytest.raises(ValueError, match="batch_size 6 does not split evenly over 4 processes"):
        micro_batching(TrainConfig(batch_size=6), World(0, 4))
    with pytest.raises(ValueError, match="micro_batch 3 does not divide the 4 samples a process takes"):
        micro_batching(TrainConfig(batch_size=8, micro_batch=3), World(0, 2))


def test_the_learning_rate_follows_the_global_batch_by_the_stated_rule() -> None:
    assert scaled_lr(TrainConfig(lr=2e-4, lr_batch=4, batch_size=4)) == 2e-4
    assert scaled_lr(TrainConfig(lr=2e-4, lr_batch=1, batch_size=16)) == pytest.approx(8e-4)  # sqrt
    linear = TrainConfig(lr=2e-4, lr_batch=1, batch_size=16, lr_scaling="linear")
    assert scaled_lr(linear) == pytest.approx(3.2e-3)
    assert scaled_lr(TrainConfig(lr=2e-4, lr_batch=1, batch_size=16, lr_scaling="none")) == 2e-4
