"""Small stages for the engine's tests (loaded in subprocesses through $DPPIPE_PLUGINS=tests.stagelib)."""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from dppipe.errors import StageError
from dppipe.manifest import Frozen
from dppipe.stage import ArraySpec, Outputs, Slot, Stage, register


class DoubleParams(Frozen):
    factor: float = Field(2.0, description="multiplier")
    sleep_s: float = Field(0.0, ge=0, description="seconds to sleep while writing (kill tests)")
    fail_on: list[str] = Field(default_factory=list, description="episodes that fail")


@register
class TDouble(Stage):
    name = "t_double"
    version = "1"
    Params = DoubleParams
    slots = {"source": Slot(default="ingest")}

    def outputs(self, p):
        return {"value": ArraySpec("float64", ("T",)), "big": ArraySpec("float32", ("T", 64))}

    def run(self, ctx):
        if ctx.episode in ctx.params.fail_on:
            raise StageError(f"{ctx.episode}: told to fail")
        ts = ctx.inputs["source"].array("timestamps")
        if ctx.params.sleep_s:
            time.sleep(ctx.params.sleep_s)
        big = np.repeat((ts * ctx.params.factor).astype(np.float32)[:, None], 64, axis=1)
        return Outputs(arrays={"value": ts * ctx.params.factor, "big": big}, metrics={"n": len(ts)})


class SumParams(Frozen):
    offset: float = 0.0


@register
class TSum(Stage):
    name = "t_sum"
    version = "1"
    Params = SumParams
    mode = "set"
    slots = {"parts": Slot(default="t_double", many=True)}

    def outputs(self, p):
        return {"total": ArraySpec("float64", (1,)), "episode_ends": ArraySpec("int64", ("E",))}

    def run(self, ctx):
        parts = [a.array("value") for a in ctx.inputs["parts"]]
        total = np.array([sum(float(v.sum()) for v in parts) + ctx.params.offset])
        return Outputs(arrays={"total": total, "episode_ends": np.cumsum([len(v) for v in parts]).astype(np.int64)},
                       attrs={"episodes": [a.episode for a in ctx.inputs["parts"]]})


class BadParams(Frozen):
    pass


@register
class TBadSchema(Stage):
    name = "t_bad_schema"
    version = "1"
    Params = BadParams
    slots = {"source": Slot(default="ingest")}

    def outputs(self, p):
        return {"value": ArraySpec("float64", ("T", 3))}

    def run(self, ctx):
        return Outputs(arrays={"value": np.zeros((4, 2))})


class AfterParams(Frozen):
    scale: float = Field(1.0, description="multiplier of the total")


@register
class TAfter(Stage):
    name = "t_after"
    version = "1"
    Params = AfterParams
    mode = "set"
    slots = {"total": Slot(default="t_sum")}

    def outputs(self, p):
        return {"scaled": ArraySpec("float64", (1,))}

    def run(self, ctx):
        return Outputs(arrays={"scaled": ctx.inputs["total"].array("total") * ctx.params.scale})


class OptParams(Frozen):
    pass


@register
class TOpt(Stage):
    name = "t_opt"
    version = "1"
    Params = OptParams
    mode = "set"
    slots = {"maybe": Slot(default="t_sum", optional=True)}

    def outputs(self, p):
        return {"given": ArraySpec("bool", (1,))}

    def run(self, ctx):
        return Outputs(arrays={"given": np.array([ctx.inputs.get("maybe") is not None])})
