"""What ``v2i train --resume`` checks before it continues a run: that it is the same run."""

from __future__ import annotations

from pathlib import Path

from shared.training.config import RunConfig

# settings a resumed run may change: they split the same global batches another way (micro-batch
# sizes, loader processes), so the samples, the losses and the schedule stay those of the run
SAME_RUN_ANY_WAY = ("micro_batch", "workers")


def run_config_of(state: dict) -> dict:
    """A training checkpoint's run settings, as ``RunConfig.model_dump`` lays them out."""
    return {"network": state["network"]["config"], **state["training"]}


def resumed_total(state: dict, cfg: RunConfig, last: Path, total: int, max_steps: int | None) -> int:
    """The schedule length a resumed run continues: its own. ValueError (one line) when the
    settings given now differ from the run's, which would make it another run."""
    # through the config model: a run written before a setting existed has its default
    run_cfg = RunConfig(**run_config_of(state)).model_dump(mode="json")
    now = cfg.model_dump(mode="json")
    for same in SAME_RUN_ANY_WAY:  # how the run is spread over processes and loaders, not what it is
        run_cfg["train"].pop(same), now["train"].pop(same)
    if run_cfg != now:
        key, then_value, now_value = first_difference(run_cfg, now)
        raise ValueError(
            f"--resume: {last} was trained with {key} = {then_value!r}, not {now_value!r}: "
            "resume with the run's settings (v2i train --resume without settings flags takes them)"
        )
    run_total = state.get("total", total)  # files written before it was stored: as computed now
    if max_steps is not None and min(max_steps, total) != run_total:
        raise ValueError(f"--resume: {last} runs {run_total} steps in all, not --max-steps {max_steps}")
    return run_total


def first_difference(a: object, b: object, path: str = "") -> tuple[str, object, object]:
    """The dotted key where two config dicts first differ, and the two values there."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in list(a) + [k for k in b if k not in a]:
            if a.get(key) != b.get(key):
                return first_difference(a.get(key), b.get(key), f"{path}.{key}" if path else key)
    return path or "<config>", a, b
