"""A monocular model as one frozen TorchScript graph, for serving.

Eager PyTorch dispatches every operator from Python, so each of a forward's hundreds of
operators needs the GIL: in a node whose other threads receive and publish messages, the
forward waits for it again and again. A traced and frozen graph runs in C++ from one call with
the GIL released, and freezing folds the batch norms into the convolutions. The traced graph is
checked against the eager model before it is used; a model that does not trace to the same
output, or a torch without ``torch.jit``, is served eagerly.

torch 2.14 marks ``torch.jit`` deprecated in favour of ``torch.compile``, which needs a C++
toolchain at run time and minutes of compilation on a 2-core CPU; the onnxruntime backend
(``export.py``) is the other way to run a model without the GIL.
"""

from __future__ import annotations

import warnings

import torch

from .checkpoints import MonocularModel
from .export import example_inputs

__all__ = ["FrozenModel", "freeze_for_inference"]

# Traced against eager on random inputs: the same model within float32 rounding.
_MAX_DIFFERENCE = 1e-4


class FrozenModel:
    """A traced, frozen copy of a model with its ``kind`` and ``config``; called like it, with
    (N, ...) float32 tensors on its device, in inference mode."""

    def __init__(self, graph: torch.jit.ScriptModule, model: MonocularModel):
        self.kind, self.config = model.kind, model.config
        self._graph = graph

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        """The traced model's output for ``inputs``, in inference mode."""
        with torch.inference_mode():
            return self._graph(*inputs)


def freeze_for_inference(model: MonocularModel) -> FrozenModel | MonocularModel:
    """The model traced at batch 1, frozen and checked at batches 1 and 3 against eager; the
    eager model itself (in eval mode) where tracing fails or changes the output.

    Args:
        model: either kind, on the device it is to run on.
    """
    model.eval()
    device = next(model.parameters()).device
    example = tuple(tensor.to(device) for tensor in example_inputs(model, batch=1))
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # the input checks in forward become constants of the trace: the caller's
            # batches are built to the model's shapes
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", FutureWarning)  # the deprecation, see above
            graph = torch.jit.freeze(torch.jit.trace(model, example))
        frozen = FrozenModel(graph, model)
        for batch in (1, 3):
            inputs = tuple(t.to(device) for t in example_inputs(model, batch=batch, seed=batch))
            with torch.no_grad():
                difference = (frozen(*inputs) - model(*inputs)).abs().max().item()
            if not difference <= _MAX_DIFFERENCE:
                return model
    except (RuntimeError, AttributeError, torch.jit.Error):
        return model
    return frozen
