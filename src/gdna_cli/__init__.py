"""gdna-cli: generative detailed neural avatars (gDNA, CVPR 2022) on the free Anny body model.

The Python API is :mod:`gdna_cli.api` (``from gdna_cli import api``: load_model, sample, repose,
render, fit). ``gdna_cli.load_model``, ``gdna_cli.sample`` and ``gdna_cli.repose`` are the same
functions, loaded on first use so that ``import gdna_cli`` stays light (no torch). render and fit
are on ``gdna_cli.api`` only: ``gdna_cli.render`` and ``gdna_cli.fit`` are the renderer module and
the registration package.
"""

__version__ = "0.1.0"

_API_NAMES = ("load_model", "sample", "repose", "Model", "PosedMeshes")


def __getattr__(name: str):
    """PEP 562: import the API on first use of one of its names."""
    if name == "api" or name in _API_NAMES:
        import importlib

        api = importlib.import_module("gdna_cli.api")
        return api if name == "api" else getattr(api, name)
    raise AttributeError(f"module 'gdna_cli' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), "api", *_API_NAMES})
