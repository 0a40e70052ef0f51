"""Shared fixtures. The body model is built once per test session (first build: about a minute)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def body():
    from gdna_cli.body import load_body_model

    return load_body_model()


@pytest.fixture(scope="session")
def rig_skeleton(body):
    from gdna_cli.formats.bvh import RigSkeleton

    return RigSkeleton.from_body()


@pytest.fixture(scope="session")
def dev_model_file(body, tmp_path_factory):
    """A real model file (tiny architecture) whose occupancy is fitted briefly to two canonical bodies (~15 s)."""
    import torch

    from gdna_cli.devmodels import TINY, BodyFit, write_body_model

    betas = torch.tensor([[0.5, 0.5, 0.5, 0.5, 0.5, 0.5], [0.2, 0.4, 0.5, 0.7, 0.3, 0.5]])
    fit = BodyFit(steps=80, skinning_steps=40, points=1024, pool=20_000)
    return write_body_model(tmp_path_factory.mktemp("model") / "model.pt", body, betas, TINY, fit)
