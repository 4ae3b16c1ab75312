"""Export of a trained 3DPVNet to ONNX, checked against PyTorch with ONNX Runtime.

The ONNX graph is :class:`patchvote.model.net.PatchVoteNet` in eval mode (WNFF uses its expected
reference vectors, batch norm its running statistics), opset ``OPSET``:

inputs   points     (P, n, 3) float32  each patch's points in its LPCF, divided by r
         centres    (B,)      int64    index into P of each neighbourhood's centre patch
         neighbours (B, k)    int64    indices into P of its k neighbours
         omega      (B, k)    float32  WNFF weights of the neighbours, 1 - distance / D
         geometry   (B, k, 9) float32  each neighbour's centroid / r and first and third LPCF axes, in
                                       the centre's LPCF
output   raw        (B, M (6 | 9) [+ M]) float32 the transformation vectors of T_l2o, M hypotheses

Inputs a network does not use are left out of its graph (omega with ``concat`` fusion; all but points
and centres with fusion ``none``): feed those the graph declares. P and B are dynamic; n and k are those of the checkpoint (metadata ``points``, ``neighbours``). The
inputs are what :func:`patchvote.patches.cut_patches` produces (``inputs``, ``arange(m)``,
``neighbours``, ``omega``, ``geometry``). Decoding ``raw`` (metadata ``rotation``, ``hypotheses`` M): it
holds M blocks, one per hypothesis, then (M > 1) M confidence logits (softmax: each hypothesis'
weight). Of each block, the first 6 values
(``rot6d``: the first two columns of R_l2o, Gram-Schmidt orthonormalised, the third their cross
product, as :func:`patchvote.geometry.rotations.rotation_6d_to_matrix`) or 3 values (``axis-angle``: a
rotation vector) give R_l2o; the next 3 are t_l2o in units of r, so t_l2o mm = those · ``radius`` ·
``diameter`` (metadata, mm). The pose vote of patch i is then ``inv(T_l2o @ T_g2l)`` with T_g2l the
patch's frame (:func:`patchvote.voting.votes`).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from patchvote.bop.io import atomic_write
from patchvote.errors import ConfigError, PatchvoteError
from patchvote.train.checkpoint import load_checkpoint

__all__ = ["OPSET", "INPUTS", "OUTPUT", "ExportReport", "example_inputs", "export_onnx", "run_onnx"]

OPSET = 17
INPUTS = ("points", "centres", "neighbours", "omega", "geometry")
OUTPUT = "raw"
TOLERANCE = 1e-4  # max abs difference between ONNX Runtime and PyTorch accepted by the check


@dataclass(frozen=True)
class ExportReport:
    """path: the ONNX file; max_abs_diff: largest |ONNX Runtime - PyTorch| over the checked inputs;
    checked: the (P, B) sizes checked; metadata: what the file records for decoding."""

    path: Path
    max_abs_diff: float
    checked: tuple[tuple[int, int], ...]
    metadata: dict[str, str]


def example_inputs(P: int, B: int, n: int, k: int, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
    """Random inputs of the network's form: P patches of n points in the unit ball, B neighbourhoods
    with centres and k neighbours drawn among them, weights in [0, 1], unit axes. Returns the five
    input tensors in ``INPUTS`` order."""
    g = generator
    points = torch.randn(P, n, 3, generator=g)
    points = points / points.norm(dim=2, keepdim=True).clamp_min(1e-6) * torch.rand(P, n, 1, generator=g)
    centres = torch.randint(0, P, (B,), generator=g)
    neighbours = torch.randint(0, P, (B, k), generator=g)
    omega = torch.rand(B, k, generator=g)
    axes = torch.randn(B, k, 2, 3, generator=g)
    axes = axes / axes.norm(dim=3, keepdim=True).clamp_min(1e-6)
    geometry = torch.cat([torch.randn(B, k, 3, generator=g), axes.flatten(2)], dim=2)
    return points, centres, neighbours, omega, geometry


def _onnx_modules():
    try:
        import onnx
        import onnxruntime
    except ImportError as e:
        raise ConfigError(f"export-onnx needs the packages onnx and onnxruntime ({e}); install them with "
                          "pip install 'patchvote[onnx]' (or pip install onnx onnxruntime)") from None
    return onnx, onnxruntime


def run_onnx(path: str | Path, inputs: tuple[np.ndarray, ...] | tuple[torch.Tensor, ...]) -> np.ndarray:
    """Run an exported network with ONNX Runtime (CPU). Args: the five inputs in ``INPUTS`` order (those
    the graph does not declare are ignored). Returns: raw (B, 6|9) float32."""
    _, ort = _onnx_modules()
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    wanted = {i.name for i in session.get_inputs()}
    feed = {name: (x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)) for name, x in zip(INPUTS, inputs)
            if name in wanted}
    return session.run([OUTPUT], feed)[0]


def export_onnx(checkpoint: str | Path, out: str | Path, patches: int = 96, seed: int = 0) -> ExportReport:
    """Export a checkpoint folder's network to ONNX and check it.

    Args: checkpoint: a ``obj_XXXXXX/`` folder of ``patchvote train``; out: the .onnx file (written
    atomically, only once the check passed); patches: P = B of the tracing input (m, the patches of
    one segment); seed: of the random check inputs.
    The check runs ONNX Runtime and PyTorch on random inputs of two sizes, (P, B) = (patches,
    patches) and (2 patches + 3, patches // 2 + 1), so the dynamic axes are exercised.
    Returns: ExportReport. Raises: CheckpointError for a missing or bad checkpoint; ConfigError
    without onnx/onnxruntime or for patches < 1; PatchvoteError when ONNX Runtime's output differs
    from PyTorch's by more than ``TOLERANCE``.
    """
    onnx, _ = _onnx_modules()
    if patches < 1:
        raise ConfigError(f"--patches: expected at least 1, got {patches}")
    net, cfg, info = load_checkpoint(checkpoint)
    net = net.eval()
    n, k = cfg.patch.points, cfg.patch.neighbours
    g = torch.Generator().manual_seed(seed)
    metadata = {"producer": "patchvote", "obj_id": str(info.obj_id), "diameter": repr(info.diameter),
                "radius": repr(cfg.patch.radius), "points": str(n), "neighbours": str(k), "rotation": cfg.net.rotation,
                "hypotheses": str(cfg.net.hypotheses), "model_sha256": info.model_sha256, "epoch": str(info.epoch),
                "raw": "per hypothesis: rotation (6: rot6d, 3: axis-angle) then t_l2o / r (3); then, if hypotheses > 1, "
                       "one confidence logit per hypothesis"}
    sizes = ((patches, patches), (2 * patches + 3, patches // 2 + 1))
    out = Path(out)

    def write(tmp: Path) -> None:
        trace = example_inputs(*sizes[0], n, k, g)
        dynamic = {"points": {0: "P"}, "centres": {0: "B"}, "neighbours": {0: "B"}, "omega": {0: "B"},
                   "geometry": {0: "B"}, OUTPUT: {0: "B"}}
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and tracer notes
            torch.onnx.export(net, trace, str(tmp), input_names=list(INPUTS), output_names=[OUTPUT],
                              dynamic_axes=dynamic, opset_version=OPSET, dynamo=False)
        model = onnx.load(str(tmp))
        onnx.checker.check_model(model)
        for key, value in metadata.items():
            model.metadata_props.add(key=key, value=value)
        onnx.save(model, str(tmp))
        diffs = []
        for P, B in sizes:
            x = trace if (P, B) == sizes[0] else example_inputs(P, B, n, k, g)
            with torch.no_grad():
                ref = net(*x).numpy()
            got = run_onnx(tmp, x)
            if got.shape != ref.shape:
                raise PatchvoteError(f"{out}: ONNX Runtime gave shape {got.shape}, PyTorch {ref.shape} for P={P}, B={B}")
            diffs.append(float(np.abs(got - ref).max()))
        report["max_abs_diff"] = max(diffs)
        if report["max_abs_diff"] > TOLERANCE:
            raise PatchvoteError(f"{out}: ONNX Runtime's output differs from PyTorch's by {report['max_abs_diff']:.3g} "
                                 f"(> {TOLERANCE}); file not written")

    report: dict[str, float] = {}
    atomic_write(out, write)
    return ExportReport(out, report["max_abs_diff"], sizes, metadata)
