"""Behaviour unchanged by the redesign: what every producer writes and the dataset serves equals
the fingerprint made before it (tests/helpers/reference.py), and a checkpoint of the format
written before it loads."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from tests.helpers.reference import FIXTURE, compare, fingerprint

pytestmark = [pytest.mark.render, pytest.mark.slow]
META_V1 = Path(__file__).parent / "fixtures" / "checkpoint_meta_v1.json"


def test_outputs_equal_the_pre_redesign_reference(tmp_path: Path) -> None:
    got = json.loads(json.dumps(fingerprint(tmp_path), sort_keys=True))
    diffs = compare(got, json.loads(FIXTURE.read_text()))
    assert not diffs, "\n".join(diffs[:40])


def test_a_version_1_checkpoint_loads(tmp_path: Path) -> None:
    """A checkpoint payload as the training module wrote it before the redesign (its meta, with
    weights made here for its architecture) loads into a runnable policy with the same
    normalizers, state names, cameras and action split."""
    from geohat_data.training import load_policy
    from geohat_data.training.checkpoint import build_policy

    meta = json.loads(META_V1.read_text())
    torch.manual_seed(0)
    policy = build_policy(meta)
    names = meta["ema"]["names"]
    params = dict(policy.named_parameters())
    meta["ema"]["state"]["shadow_params"] = [params[n].detach().clone() + 1.0 for n in names]
    state = {f"policy.{k}": v for k, v in policy.state_dict().items()}
    path = tmp_path / "v1.ckpt"
    torch.save({"state_dict": state, "geohat": meta, "global_step": meta["global_step"]}, path)
    runnable = load_policy(path, device="cpu")
    assert runnable.state_names == meta["normalizers"]["state"]["names"]
    assert runnable.action_dim == meta["arm_dim"] + meta["base_dim"]
    assert list(runnable.camera_names) == meta["camera_names"]
    loaded = dict(runnable.policy.named_parameters())
    # The EMA weights are the ones loaded (shadow = raw + 1).
    first = names[0]
    torch.testing.assert_close(loaded[first], params[first].detach() + 1.0)
