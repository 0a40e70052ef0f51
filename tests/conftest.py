"""Shared fixtures. The body model is built once per test session (first build: about a minute)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def body():
    from gdna_cli.body import load_body_model

    return load_body_model()


@pytest.fixture(scope="session")
def rig_skeleton(body):
    from gdna_cli.bvh import RigSkeleton

    return RigSkeleton.from_body()
