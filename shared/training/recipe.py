"""`v2i recipe RECIPE.yaml`: rebuild shipped checkpoints from nothing, step by step, resumable.

A recipe (recipes/tiny.yaml) names the datasets by seed, the training stages of each network
(each starts from the one before, ``--init``), the average of its last stages and the fit of its
heads; ``plan`` turns it into steps, each with one output under ``--out``, run in order:

    generate datasets -> train each stage -> average -> fit rescorer -> fit strip refiner
    -> fit crossing refiner -> fit placement scorer -> ship (copy to the recipe's path)

A step whose output is there is done; a killed training stage resumes from its ``last.pt``
(``v2i train --resume``), so a killed recipe goes on where it stopped. ``smoke`` runs the same
steps on small datasets at a few steps each, and ships into ``--out``: it checks the recipe
end to end in minutes, it does not make a network worth shipping.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from pydantic import Field, model_validator

from shared.data.synthetic.config import load_config
from shared.data.synthetic.generate import generate
from shared.io import read_yaml_mapping
from shared.model.config import Strict, merge
from shared.training.config import TrainMode, load_run_config
from shared.training.fit import HEADS, FitConfig

# a smoke run: datasets of a few small samples, and a few steps of everything
SMOKE_DATASET = {
    "intersections": 3,
    "val_intersections": 1,
    "train_samples": 8,
    "val_samples": 4,
    "frames_per_sequence": 4,
    "front_image": {"width": 96, "height": 64},
    "rsu_image": {"width": 96, "height": 64},
}
SMOKE_STEPS = 2
SMOKE_FIT = {
    "rescorer": {"steps": 2, "every": 1},
    "strip_refiner": {"steps": 2, "every": 1, "match_m": 1e3},
    "crossing_refiner": {"steps": 2, "every": 1, "match_m": 1e3},
    "placement_scorer": {"steps": 2, "every": 1},
}
# What a unit of each step's work costs on the 2-core machine the shipped files were made on
# (seconds; measured). They drive the ETA only: the rate actually seen so far rescales them.
SECONDS_PER = {"sample": 0.05, "vi step": 1.3, "v step": 0.6, "fit frame": 0.5, "average": 5.0}


class DatasetSpec(Strict):
    preset: str = "tiny"
    seed: int
    settings: dict = Field(default_factory=dict, description="generator settings (GeneratorConfig)")


class StageSpec(Strict):
    name: str
    data: str
    config: str
    epochs: int = Field(ge=1)
    steps: int | None = Field(None, ge=1, description="its whole schedule in steps, if under its epochs")
    lr: float | None = Field(None, gt=0)


class NetworkRecipe(Strict):
    mode: TrainMode
    stages: list[StageSpec] = Field(min_length=1)
    average: list[str] = Field(default_factory=list, description="stages whose weights are averaged")
    fit_data: list[str] = Field(
        default_factory=list, description="the heads' fitting data (none: the network is used unfitted)"
    )
    fit: FitConfig | None = Field(None, description="how its heads are fitted (default: the recipe's fit)")
    ship: Path | None = Field(None, description="where the result is copied (none: it stays under --out)")

    @model_validator(mode="after")
    def _names(self) -> NetworkRecipe:
        names = [s.name for s in self.stages]
        if len(set(names)) < len(names):
            raise ValueError(f"stages: names must be distinct, got {names}")
        unknown = [n for n in self.average if n not in names]
        if unknown:
            raise ValueError(f"average: {unknown} is not a stage")
        if self.average and self.average[-1] != names[-1]:
            raise ValueError("average: must end on the last stage (the fit starts from the average)")
        return self


class Recipe(Strict):
    preset: str = "tiny"
    datasets: dict[str, DatasetSpec]
    configs: dict[str, dict]
    fit: FitConfig = Field(FitConfig(), description="how the networks' heads are fitted, unless they say")
    networks: dict[str, NetworkRecipe] = Field(min_length=1)

    @model_validator(mode="after")
    def _references(self) -> Recipe:
        for name, net in self.networks.items():
            for stage in net.stages:
                if stage.data not in self.datasets:
                    raise ValueError(f"networks.{name}: stage {stage.name}: no dataset '{stage.data}'")
                if stage.config not in self.configs:
                    raise ValueError(f"networks.{name}: stage {stage.name}: no config '{stage.config}'")
            missing = [d for d in net.fit_data if d not in self.datasets]
            if missing:
                raise ValueError(f"networks.{name}: fit_data: no dataset '{missing[0]}'")
        return self


def load_recipe(path: Path) -> Recipe:
    """The recipe file, validated (a ValidationError or a one-line ValueError naming it)."""
    return Recipe(**read_yaml_mapping(Path(path), "recipe"))


@dataclass
class Step:
    """One step of a recipe: what it is, where its output goes, its estimated cost (seconds), how
    to run it and, where its output existing does not say it, whether it is done."""

    name: str
    output: Path
    cost_s: float
    run: Callable[[], None]
    finished: Callable[[], bool] | None = None

    @property
    def done(self) -> bool:
        return self.finished() if self.finished is not None else self.output.exists()


def native_bf16() -> bool:
    """Whether bf16 convolutions run natively here (a CUDA GPU, or a CPU with AMX / AVX-512 BF16)."""
    return torch.cuda.is_available() or bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def plan(recipe: Recipe, out: Path, smoke: bool = False, command: str = "") -> list[Step]:
    """The recipe's steps, in the order they run."""
    steps = [dataset_step(name, spec, out, smoke) for name, spec in recipe.datasets.items()]
    bf16 = native_bf16()
    for name, net in recipe.networks.items():
        steps += network_steps(recipe, name, net, out, smoke, bf16, command)
    return steps


def dataset_step(name: str, spec: DatasetSpec, out: Path, smoke: bool) -> Step:
    folder = out / "data" / name
    cfg = load_config(spec.preset, seed=spec.seed, **merge(spec.settings, SMOKE_DATASET if smoke else {}))

    def run() -> None:
        generate(cfg, folder, overwrite=True, progress=False)

    samples = cfg.train_samples + cfg.val_samples
    return Step(
        f"generate {name} (seed {spec.seed}, {samples} samples)",
        folder / "index.json",
        samples * SECONDS_PER["sample"],
        run,
    )


def network_steps(
    recipe: Recipe, name: str, net: NetworkRecipe, out: Path, smoke: bool, bf16: bool, command: str
) -> list[Step]:
    """One network's training stages, its average, its heads' fits and its shipping."""
    from shared.training.average import average_checkpoints
    from shared.training.fit import fit_heads
    from shared.training.train import train

    root = out / name
    steps, previous = [], None
    unit = SECONDS_PER["v step" if net.mode == "v" else "vi step"]
    for stage in net.stages:
        cfg = stage_config(recipe, net, stage, bf16)
        data, run_dir = out / "data" / stage.data, root / f"stage-{stage.name}"
        samples = SMOKE_DATASET["train_samples"] if smoke else recipe_samples(recipe, stage.data)
        total = SMOKE_STEPS if smoke else samples // cfg.train.batch_size * stage.epochs
        budget = SMOKE_STEPS if smoke else stage.steps
        total = min(total, budget) if budget is not None else total

        def run(cfg=cfg, data=data, run_dir=run_dir, init=previous, budget=budget) -> None:
            resume = (run_dir / "last.pt").is_file()
            train(
                cfg,
                data,
                run_dir,
                resume=resume,
                max_steps=budget,
                progress=False,
                command=command,
                init=None if resume else init,
            )

        steps.append(
            Step(f"train {name} stage {stage.name} ({total} steps)", run_dir / "model.pt", total * unit, run)
        )
        previous = run_dir / "model.pt"
    if net.average:
        sources = [root / f"stage-{s}" / "model.pt" for s in net.average]
        soup = root / "average.pt"

        def average() -> None:
            average_checkpoints(sources, soup, command)

        steps.append(
            Step(f"average {name} stages {', '.join(net.average)}", soup, SECONDS_PER["average"], average)
        )
        previous = soup
    if not net.fit_data:  # an unfitted network (the benchmark tables' rows): the last stage is its result
        return steps
    fit_cfg = net.fit or recipe.fit
    if smoke:
        fit_cfg = FitConfig(**merge(fit_cfg.model_dump(), SMOKE_FIT))
    fit_data = [out / "data" / d for d in net.fit_data]
    frames = sum(SMOKE_DATASET["train_samples"] if smoke else recipe_samples(recipe, d) for d in net.fit_data)
    modes = 1 if net.mode == "v" else 2
    for head in HEADS:
        target = root / f"fit-{head}.pt"
        every = getattr(fit_cfg, head).every

        def run(source=previous, target=target, head=head) -> None:
            fit_heads(
                source, fit_data, target, fit_cfg, start=head, stop=head, command=command, progress=False
            )

        cost = frames / every * modes * SECONDS_PER["fit frame"]
        steps.append(Step(f"fit {name} {head.replace('_', ' ')}", target, cost, run))
        previous = target
    if net.ship is None:
        return steps
    shipped = out / "shipped" / net.ship.name if smoke else net.ship
    source = previous

    def copied() -> bool:  # the file shipped is the one the recipe fitted (a clone holds an older one)
        return shipped.is_file() and source.is_file() and shipped.read_bytes() == source.read_bytes()

    steps.append(Step(f"ship {name} -> {shipped}", shipped, 0.0, lambda: ship(source, shipped), copied))
    return steps


def result_of(net: NetworkRecipe, name: str, out: Path) -> Path:
    """The file a recipe network ends as under ``out``: its last fit, its average or its last stage."""
    root = out / name
    if net.fit_data:
        return root / f"fit-{HEADS[-1]}.pt"
    if net.average:
        return root / "average.pt"
    return root / f"stage-{net.stages[-1].name}" / "model.pt"


def recipe_samples(recipe: Recipe, dataset: str) -> int:
    """How many train samples a recipe dataset holds."""
    spec = recipe.datasets[dataset]
    return load_config(spec.preset, seed=spec.seed, **spec.settings).train_samples


def stage_config(recipe: Recipe, net: NetworkRecipe, stage: StageSpec, bf16: bool):
    """A stage's RunConfig: the preset, its named config, the network's mode, its epochs and lr.
    bf16 where the recipe asks for it and this machine runs it natively, else fp32."""
    overrides = merge(recipe.configs[stage.config], {"train": {"mode": net.mode, "epochs": stage.epochs}})
    if stage.lr is not None:
        overrides = merge(overrides, {"train": {"lr": stage.lr}})
    if overrides.get("train", {}).get("precision") == "bf16" and not bf16:
        overrides = merge(overrides, {"train": {"precision": "fp32"}})
    return load_run_config(recipe.preset, overrides=overrides)


def ship(source: Path, target: Path) -> None:
    """Copy the fitted file into place atomically."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp")
    shutil.copyfile(source, tmp)
    tmp.replace(target)


def run_recipe(recipe: Recipe, out: Path, smoke: bool = False, command: str = "") -> list[Step]:
    """Run every step not yet done, printing progress and an ETA; returns the steps."""
    steps = plan(recipe, out, smoke, command)
    if not native_bf16():
        print("note: no native bf16 here: the stages the recipe trains in bf16 run in fp32", flush=True)
    todo = [s for s in steps if not s.done]
    left = sum(s.cost_s for s in todo)
    spent, estimated = 0.0, 0.0
    print(
        f"{len(steps) - len(todo)} of {len(steps)} steps already done; about {hours(left)} to go", flush=True
    )
    for i, step in enumerate(todo, 1):
        start = time.perf_counter()
        print(f"[{i}/{len(todo)}] {step.name}", flush=True)
        step.run()
        took = time.perf_counter() - start
        spent, estimated, left = spent + took, estimated + step.cost_s, left - step.cost_s
        # the estimates scaled by how this machine has done against them so far
        rate = spent / estimated if estimated > 0 else 1.0
        print(f"      done in {hours(took)}; ETA {hours(left * rate)}", flush=True)
    print(f"recipe done in {hours(spent)}", flush=True)
    return steps


def hours(seconds: float) -> str:
    """3725 -> '1 h 02 min', 125 -> '2 min', 5 -> '5 s'."""
    if seconds < 60:
        return f"{seconds:.0f} s"
    minutes = int(seconds // 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{minutes} min"
