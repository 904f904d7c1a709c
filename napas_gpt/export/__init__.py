"""napas_gpt.export: turn a trained GP into deployable posterior-mean predictors.

The GP stage produces a posterior mean in plain numbers
(:class:`~napas_gpt.gp.posterior.PosteriorMean`); :mod:`napas_gpt.export.from_gp` turns it
into a :class:`PredictorSpec` (paper eq. 9 kernel, domain box, clamp, metadata). From the
spec this package writes, all loadable without napas_gpt or gpytorch:

* an eager :class:`GPMeanPredictor` (``nn.Module``, float64, buffers only),
* TorchScript ``predictor.pt`` (:func:`save_torchscript` / :func:`load_torchscript`),
* torch.export ``predictor.pt2`` (:func:`save_torch_export` / :func:`load_torch_export`),
* C99 ``napas_ff.h`` / ``napas_ff.c`` (:func:`write_c_predictor`, :func:`compile_c_predictor`,
  :class:`CPredictor`).

A spec may carry a compensation feedforward (:class:`CompensationSpec`: wrench terms that
are monomials of the 24 reference signals, :mod:`napas_gpt.export.compensation`), exported
in every format next to the GP (``compensation_checked`` / ``napas_ff_compensation``).

Every predictor returns the clamped F_z feedforward and reports out-of-domain inputs; see
:mod:`napas_gpt.export.torch_export` for the real-time API. :func:`reference_predict` is
the literal numpy oracle used for parity tests.
"""

from napas_gpt.export.c_export import (
    CPredictor,
    compile_c_predictor,
    find_c_compiler,
    write_c_predictor,
)
from napas_gpt.export.compensation import (
    REF_SIGNALS,
    CompensationSpec,
    CompensationTerm,
    reference_compensation,
)
from napas_gpt.export.folded import FoldedPredictor, fold_constants
from napas_gpt.export.meta import META_FORMAT_VERSION, check_meta, export_meta
from napas_gpt.export.oracle import (
    reference_kernel,
    reference_out_of_domain,
    reference_predict,
    reference_std,
)
from napas_gpt.export.spec import KERNELS, PredictorSpec, load_spec, save_spec
from napas_gpt.export.torch_export import (
    GPMeanPredictor,
    LoadedPredictor,
    load_predictor,
    load_torch_export,
    load_torchscript,
    save_torch_export,
    save_torchscript,
)

__all__ = [
    "KERNELS",
    "META_FORMAT_VERSION",
    "REF_SIGNALS",
    "CPredictor",
    "CompensationSpec",
    "CompensationTerm",
    "FoldedPredictor",
    "GPMeanPredictor",
    "LoadedPredictor",
    "PredictorSpec",
    "check_meta",
    "compile_c_predictor",
    "export_meta",
    "find_c_compiler",
    "fold_constants",
    "load_predictor",
    "load_spec",
    "load_torch_export",
    "load_torchscript",
    "reference_compensation",
    "reference_kernel",
    "reference_out_of_domain",
    "reference_predict",
    "reference_std",
    "save_spec",
    "save_torch_export",
    "save_torchscript",
    "write_c_predictor",
]
