"""An exponential moving average of a module's weights (Polyak averaging), kept next to training.

The average smooths the last steps' optimiser noise out of the weights; training itself goes on
with the raw weights, and the model file and the metrics are written from the average.
"""

from __future__ import annotations

import torch


class WeightAverage:
    """shadow <- decay * shadow + (1 - decay) * weights, over the module's floating-point state."""

    def __init__(self, module: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"weight-average decay must be in (0, 1), got {decay}")
        self.decay = decay
        self.shadow = {k: v.detach().clone() for k, v in module.state_dict().items() if v.dtype.is_floating_point}

    @torch.no_grad()
    def update(self, module: torch.nn.Module) -> None:
        for name, value in module.state_dict().items():
            if name in self.shadow:
                self.shadow[name].lerp_(value, 1.0 - self.decay)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.shadow

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        if state.keys() != self.shadow.keys():
            raise KeyError("weight average of another model")
        self.shadow = {k: v.detach().clone() for k, v in state.items()}

    @torch.no_grad()
    def copy_to(self, module: torch.nn.Module) -> None:
        """Overwrite the module's weights with the average."""
        module.load_state_dict({**module.state_dict(), **self.shadow})
