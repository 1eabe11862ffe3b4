"""Contract tests over every registered stage: declarations that `plan` relies on, without running."""

from __future__ import annotations

import re

import pytest

from dppipe.stage import ArraySpec, Slot, Stage, all_stages

BUILTIN = ["ingest", "segment", "depth_lift", "hand_track", "contact_annotate", "tokenize", "train",
           "ik_retarget", "deploy"]


def _stages():
    return {k: v for k, v in all_stages().items() if not k.startswith("t_")}


def test_every_builtin_stage_is_registered():
    missing = [s for s in BUILTIN if s not in _stages()]
    assert not missing, f"stages not registered: {missing}"


@pytest.mark.parametrize("name", BUILTIN)
def test_stage_declares_its_contract(name):
    stage = _stages().get(name)
    if stage is None:
        pytest.fail(f"stage '{name}' is not registered")
    assert isinstance(stage, Stage)
    assert re.fullmatch(r"[0-9]+(\.[0-9]+)*", stage.version), f"{name}: version '{stage.version}' is not explicit"
    assert stage.mode in ("episode", "set", "source")
    params = stage.parse_params({})
    # every params field is documented (what a user reads in the manifest)
    undocumented = [f for f, info in stage.Params.model_fields.items() if not info.description]
    assert not undocumented, f"{name}: params without a description: {undocumented}"
    # the output schema is declared without running, with dtypes and dims
    schema = stage.outputs(params)
    assert schema, f"{name}: declares no outputs"
    for arr, spec in schema.items():
        assert isinstance(spec, ArraySpec) and spec.dims is not None, (name, arr)
        import numpy as np

        np.dtype(spec.dtype)
    for slot, decl in stage.slots.items():
        assert isinstance(decl, Slot) and decl.default, (name, slot)
    # keys are deterministic functions of the declaration
    b1, b2 = stage.backend(params), stage.backend(params)
    assert b1 == b2
    # unknown params are refused with the valid keys named
    with pytest.raises(Exception, match="unknown key 'definitely_not_a_param'"):
        stage.parse_params({"definitely_not_a_param": 1})
