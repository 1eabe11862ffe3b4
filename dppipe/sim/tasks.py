"""The task registry: a task is a composition of a scene recipe, a target and a success check.

Variants are compositions, not copies: `pick-place/<object>` puts one default object in a start cell;
`multi-object/<object>` fills all four cells and names one target; `novel/<object>` swaps the object
for another of its category (size, colour, texture). Tool tasks (open a microwave, brush, spray) are
new `kind`s registered the same way, with their own scene recipe and success check.

    spec = get_task("pick-place/ball")
    placements, target = spec.sample(rng, cell=2)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from pydantic import Field, model_validator

from dppipe.errors import ConfigError
from dppipe.manifest import Frozen
from dppipe.sim import world as W


@dataclass(frozen=True)
class TaskSpec:
    """A registered task. `sample(rng, cell)` -> (placements, target index); target first in names."""

    name: str
    kind: str
    category: str
    recipe: Callable[[np.random.Generator, str, int], list]
    verb: str = "pick the {target} and place it in the {container}"
    success: Callable = W.in_container

    def sample(self, rng: np.random.Generator, cell: int | None = None) -> list:
        cell = int(rng.integers(0, len(W.CELLS))) if cell is None else int(cell)
        return self.recipe(rng, self.category, cell)

    def instruction(self, target_name: str) -> str:
        return self.verb.format(target=target_name, container=W.CONTAINER_NAME)


def _single(rng, category, cell):
    return [W.place_in_cell(W.DEFAULT_OBJECTS[category], cell, rng)]


def _novel(rng, category, cell):
    return [W.place_in_cell(W.novel_variant(category, rng), cell, rng)]


def _multi(rng, category, cell):
    others = [c for c in W.CATEGORIES if c != category]
    rng.shuffle(others)
    cells = [c for c in range(len(W.CELLS)) if c != cell]
    out = [W.place_in_cell(W.DEFAULT_OBJECTS[category], cell, rng, jitter=0.01)]
    for c, other in zip(cells, others[:3]):
        out.append(W.place_in_cell(W.DEFAULT_OBJECTS[other], c, rng, jitter=0.01))
    return out


_REGISTRY: dict[str, TaskSpec] = {}


def register(spec: TaskSpec) -> TaskSpec:
    if spec.name in _REGISTRY:
        raise ConfigError(f"task '{spec.name}' is already registered")
    _REGISTRY[spec.name] = spec
    return spec


def get_task(name: str) -> TaskSpec:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ConfigError(f"unknown task '{name}'; registered: {', '.join(sorted(_REGISTRY))}") from None


def task_names() -> list[str]:
    return sorted(_REGISTRY)


for _cat in W.CATEGORIES:
    register(TaskSpec(f"pick-place/{_cat}", "pick-place", _cat, _single))
    register(TaskSpec(f"multi-object/{_cat}", "multi-object", _cat, _multi))
    register(TaskSpec(f"novel/{_cat}", "novel", _cat, _novel))


def resolve(task: str, category: str) -> TaskSpec:
    """`task` is a kind ('pick-place') plus an object, or a full registered name."""
    if "/" in task:
        return get_task(task)
    return get_task(f"{task}/{category}")


# ---- evaluation suites (manifests/tasks/*.yaml) ------------------------------------------------------


class TaskSuite(Frozen):
    """An evaluation protocol: which registered tasks, from which start cells, how many trials each."""

    name: str
    kind: str = Field(description="Registered task kind: pick-place | multi-object | novel (tool tasks later).")
    objects: list[str] = Field(description="Object categories; each names the task '<kind>/<object>'.")
    cells: list[int] = Field(default_factory=lambda: [0, 1, 2, 3], description="Start cells of the 2x2 grid.")
    trials_per_cell: int = Field(default=6, ge=1, description="Paper: 6 trials per position = 24 per object.")

    @model_validator(mode="after")
    def _known(self):
        for o in self.objects:
            get_task(f"{self.kind}/{o}")
        bad = [c for c in self.cells if not 0 <= c < len(W.CELLS)]
        if bad:
            raise ValueError(f"cells must be in 0..{len(W.CELLS) - 1}, got {bad}")
        return self

    def trials(self) -> list[tuple[str, int, int]]:
        """(task name, cell, trial index) for every trial, in a fixed order."""
        return [(f"{self.kind}/{o}", c, k) for o in self.objects for c in self.cells for k in range(self.trials_per_cell)]


def load_suite(path) -> TaskSuite:
    from dppipe.manifest import load_yaml, parse

    return parse(TaskSuite, load_yaml(path), str(path))
