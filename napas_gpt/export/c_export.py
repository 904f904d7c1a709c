"""C99 export of the GP posterior-mean predictor, plus a ctypes wrapper for testing.

:func:`write_c_predictor` writes ``napas_ff.h`` / ``napas_ff.c`` from the templates in
``napas_gpt/export/templates`` (``string.Template``, ``${key}`` placeholders): every
constant as a ``static const double`` array printed with ``%.17g`` (round-trip exact), only
``<math.h>``, no allocation, no globals written. The generated API (prefix ``napas_ff``)::

    double napas_ff_predict(const double w[8]);          /* clamped F_z [N]           */
    int    napas_ff_out_of_domain(const double w[8]);     /* 1: do not trust the model */
    double napas_ff_predict_checked(const double w[8], int *out_of_domain);
    void   napas_ff_predict_batch(const double *w, long n, double *out);
    void   napas_ff_predict_checked_batch(const double *w, long n, double *out, int *ood);
    const char *napas_ff_meta_json(void);                /* the meta.json, as text    */

With an exported compensation (:mod:`napas_gpt.export.compensation`) the header adds
(``NAPAS_FF_HAS_COMPENSATION``, template ``compensation.h.in``)::

    int  napas_ff_compensation(const double ref[24], double out[6]);  /* 1: out of domain */
    int  napas_ff_compensation_out_of_domain(const double ref[24]);
    void napas_ff_compensation_batch(const double *ref, long n, double *out, int *ood);

``w`` in the canonical input order (see the header comment), SI units; output and
out-of-domain rule as for the torch predictors (:mod:`napas_gpt.export.torch_export`).

Speed: the exponent of every inducing point is ``b_m + g(w) . G_m - |u|^2 / 2`` with the
24 features ``g`` computed once, ``G`` stored feature-major so the inner loop runs over
inducing points, then one ``exp`` per inducing point and a weighted sum with 8 partial
sums. ``exp``, ``sin`` and ``cos`` are inlined, branch-free polynomial versions (range
reduction + Taylor polynomial, about 2 ulp; see the generated comments), so every loop
over inducing points vectorises (at ``-O3``; at ``-O2`` the ``exp`` loop stays scalar).
Exponents below ``log(sigma1^2) - 40`` give 0: those terms are below
``4e-18 sigma1^2 |weight|``, far under double rounding of the sum.

:func:`compile_c_predictor` builds a shared library with the system compiler and
:class:`CPredictor` calls it via ctypes. The default build is portable;
``extra_flags=["-march=native", "-ffp-contract=fast"]`` is faster on the build machine
(vectorised FMA). With ``-fopenmp`` the batch functions spread rows from 512 on over the
OpenMP threads, each row bitwise equal to the single-sample call. Loading a shared
library runs native code: load only libraries you built yourself.
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import shutil
import string
import subprocess
from collections.abc import Sequence
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from napas_gpt.data.dataset import INPUT_NAMES, INPUT_UNITS
from napas_gpt.errors import NapasError
from napas_gpt.export.compensation import (
    N_AXES,
    N_REF,
    REF_SIGNALS,
    CompensationSpec,
    reference_rows,
)
from napas_gpt.export.compensation_table import flat_tables
from napas_gpt.export.folded import FoldedPredictor, fold_constants
from napas_gpt.export.meta import export_meta, parse_meta
from napas_gpt.export.spec import N_INPUTS, PredictorSpec, input_rows
from napas_gpt.io import atomic_path, atomic_write_text

EXP_CUTOFF = 40.0
"""Exponents below ``log(outputscale) - EXP_CUTOFF`` are skipped in C (term < 4.3e-18)."""

_NAME_RE = re.compile(r"^[a-z_][a-z0-9_]*$")
_TEMPLATES = files("napas_gpt.export") / "templates"
"""The C source templates (package data, ``pyproject.toml``)."""


# ---------------------------------------------------------------------- formatting
def _num(x: float) -> str:
    """A C double literal printed with ``%.17g`` (round-trip exact)."""
    text = format(float(x), ".17g")
    if float(text) != float(x):  # pragma: no cover - %.17g always round-trips
        raise AssertionError(f"{x!r} does not round-trip")
    if not any(c in text for c in ".en"):
        text += ".0"  # keep it a double literal, e.g. in a #define
    return text


def _short(x: float | None) -> str:
    """Shortest round-trip text of ``x`` for comments."""
    return repr(float(x)) if x is not None else "none"


def _array(values: np.ndarray, indent: str = "    ", per_line: int = 4) -> str:
    flat = [_num(v) for v in np.asarray(values, dtype=np.float64).ravel()]
    lines = [", ".join(flat[i : i + per_line]) for i in range(0, len(flat), per_line)]
    return ("," + "\n" + indent).join(lines)


def _matrix(values: np.ndarray) -> str:
    rows = ["    {\n        " + _array(row, indent="        ") + "\n    }" for row in values]
    return ",\n".join(rows)


def _c_string(text: str, sep: str = "\n    ") -> str:
    """A C string literal (possibly several concatenated pieces) holding ASCII ``text``."""
    tokens = []
    for ch in text:
        if ch == "\\":
            tokens.append("\\\\")
        elif ch == '"':
            tokens.append('\\"')
        elif ch == "?":  # no trigraphs under -std=c99
            tokens.append("\\?")
        elif ch == "\n":
            tokens.append("\\n")
        elif not (32 <= ord(ch) < 127):
            if ord(ch) > 127:
                raise NapasError(f"C predictor text must be ASCII, got {ch!r}")
            tokens.append(f"\\{ord(ch):03o}")  # 3-digit octal: never absorbs a digit
        else:
            tokens.append(ch)
    pieces, cur, size = [], [], 0
    for tok in tokens:  # split between escapes only, ~96 characters per line
        if size + len(tok) > 96 and cur:
            pieces.append('"' + "".join(cur) + '"')
            cur, size = [], 0
        cur.append(tok)
        size += len(tok)
    if cur or not pieces:
        pieces.append('"' + "".join(cur) + '"')
    return sep.join(pieces)


def _comment_text(text: str) -> str:
    text = str(text).encode("ascii", "backslashreplace").decode("ascii")
    return text.replace("*/", "* /").replace("/*", "/ *")


def _header_comment(spec: PredictorSpec, meta: dict[str, Any], name: str) -> str:
    up = name.upper()
    lines = [
        f"{name}: GP disturbance feedforward F_z(w) for the NAPAS planar motor (C99).",
        f"Generated by napas_gpt {meta['exporter_version']} (format {meta['format']}"
        f" version {meta['format_version']}). Do not edit: re-export instead.",
        "",
        f"Inputs w[{N_INPUTS}] in this order (SI units):",
    ]
    for i, (n, u) in enumerate(zip(INPUT_NAMES, INPUT_UNITS)):
        lines.append(
            f"  w[{i}] {n:<9} [{u}]  mean {_short(spec.input_mean[i])}  scale {_short(spec.input_scale[i])}"
            f"  domain [{_short(spec.domain_low[i])}, {_short(spec.domain_high[i])}]"
        )
    lines += [
        "Standardisation: z = (w - mean) / scale; hyperparameters are in z units (period in m).",
        f"Output: F_z [N] = output_mean + sum_m weights_m k(z, Z_m), output_mean = {_short(spec.output_mean)},",
        f"  clamped to +-{up}_CLAMP = {_short(spec.clamp)}; a non-finite input gives 0.",
        "Out of domain: outside the box, non-finite"
        + (f", or predictive std > {_short(spec.std_threshold)}" if spec.has_variance else "")
        + ".",
        f"Kernel: {spec.kernel}; M = {spec.n_inducing} inducing points; model {meta['model']}.",
        "Hyperparameters: " + json.dumps(meta["hyperparameters"]),
        f"Package version: {meta['package_version']}; dataset sha256: {meta['dataset_sha256']}",
        f"Created: {meta['metadata'].get('created', 'unknown')}",
        f"Full metadata: {name}_meta_json(). Stack use: at most about {24 * spec.n_inducing + 256} bytes per call;",
        "no allocation, no static state written: the functions are reentrant.",
    ]
    return "/*\n" + "\n".join(" * " + _comment_text(ln) if ln else " *" for ln in lines) + "\n */\n"


# ---------------------------------------------------------------------- code generation
def _template(name: str) -> string.Template:
    """A C template of ``napas_gpt/export/templates`` (``${key}`` placeholders; package data)."""
    return string.Template((_TEMPLATES / name).read_text(encoding="ascii"))


def _gen_header(spec: PredictorSpec, meta: dict[str, Any], name: str) -> str:
    up = name.upper()
    return _template("napas_ff.h.in").substitute(
        header_comment=_header_comment(spec, meta, name),
        guard=f"{up}_H",
        UP=up,
        name=name,
        format_version=meta["format_version"],
        n_inputs=N_INPUTS,
        n_inducing=spec.n_inducing,
        kernel=_c_string(spec.kernel, " "),
        model=_c_string(str(meta["model"]), " "),
        package_version=_c_string(str(meta["package_version"]), " "),
        dataset_sha256=_c_string(str(meta["dataset_sha256"]), " "),
        clamp=_num(spec.clamp),
        has_variance=1 if spec.has_variance else 0,
        names=", ".join(f'"{n}"' for n in INPUT_NAMES),
        units=", ".join(f'"{u}"' for u in INPUT_UNITS),
        compensation_api=_compensation_api(spec, name),
    )


def _compensation_api(spec: PredictorSpec, name: str) -> str:
    """The header's compensation declarations (``templates/compensation.h.in``), or ""."""
    if spec.compensation is None:
        return ""
    return _template("compensation.h.in").substitute(
        name=name, UP=name.upper(), n_ref=N_REF, n_terms=len(spec.compensation.terms)
    )


def _compensation_source(spec: PredictorSpec, name: str) -> str:
    """The compensation functions (``templates/compensation.c.in``) with this spec's table.

    C has no empty arrays: a spec without terms gets one slot with coefficient 0.
    """
    comp = spec.compensation
    if comp is None:
        return ""
    axis, coef, factors = comp.factor_table()
    if len(coef) == 0:
        axis, coef = np.zeros(1, dtype=np.int64), np.zeros(1)
        factors = np.full((1, factors.shape[1]), N_REF, dtype=np.int64)
    rows = ",\n    ".join("{ " + ", ".join(str(int(i)) for i in row) + " }" for row in factors)
    return _template("compensation.c.in").substitute(
        name=name,
        n_ref=N_REF,
        n_slots=len(coef),
        n_factors=factors.shape[1],
        axis=", ".join(str(int(a)) for a in axis),
        coef=_array(coef),
        factor=rows,
        low=_array(comp.ref_low),
        high=_array(comp.ref_high),
        used=", ".join(str(int(u)) for u in comp.used),
        clamp=_array(comp.clamp, per_line=6),
        **_table_constants(comp),
    )


def _table_constants(comp: CompensationSpec) -> dict[str, Any]:
    """The ``${tab_*}`` placeholders of ``compensation.c.in`` (a padding entry when the
    spec has no table: the arrays are then compiled out)."""
    flat = flat_tables(comp.tables, REF_SIGNALS)
    n = len(comp.tables)

    def ints(values: np.ndarray) -> str:
        return ", ".join(str(int(v)) for v in values.ravel()) or "0"

    def pairs(values: np.ndarray, fmt: Any) -> str:
        return ", ".join("{ " + ", ".join(fmt(v) for v in row) + " }" for row in values) or "0"

    return {
        "n_tables": n,
        "n_values": int(flat["values"].size),
        "tab_axis": ints(flat["axis"]),
        "tab_signal": pairs(flat["signal"], lambda v: str(int(v))),
        "tab_origin": pairs(flat["origin"], _num),
        "tab_step": pairs(flat["step"], _num),
        "tab_size": pairs(flat["size"], lambda v: str(int(v))),
        "tab_offset": ints(flat["offset"]),
        "tab_values": _array(flat["values"]),
        "tab_missing": _array((~flat["supported"]).astype(np.float64), per_line=8),
    }


def _constants(spec: PredictorSpec, f: FoldedPredictor, meta: dict[str, Any], name: str) -> str:
    """Includes, sizes and every constant of the folded predictor as ``static const``."""
    m, nf = f.n_inducing, f.n_features
    cutoff = float(np.log(spec.outputscale)) - EXP_CUTOFF
    parts: list[str] = [
        _header_comment(spec, meta, name),
        "#include <math.h>\n",
        f'#include "{name}.h"\n\n',
        f"#define NFF_M {m}\n#define NFF_F {nf}\n#define NFF_D {N_INPUTS}\n#define NFF_EXP_MAX 709.0\n\n",
        "/* u = (w - rbf_shift) * rbf_inv: standardised, centred, divided by the lengthscale */\n",
        f"static const double nff_rbf_shift[NFF_D] = {{\n    {_array(f.rbf_shift)}\n}};\n",
        f"static const double nff_rbf_inv[NFF_D] = {{\n    {_array(f.rbf_inv)}\n}};\n",
    ]
    if f.periodic:
        parts += [
            "/* theta = (w - input_mean) * omega, omega = 2 pi / period */\n",
            f"static const double nff_input_mean[NFF_D] = {{\n    {_array(f.input_mean)}\n}};\n",
            f"static const double nff_omega = {_num(f.omega)};\n",
        ]
    parts += [
        "/* exponent a_m = b[m] + sum_f g_f GT[f][m] - |u|^2/2, g = [u, cos theta, sin theta] */\n",
        f"static const double nff_GT[NFF_F][NFF_M] = {{\n{_matrix(f.G.T)}\n}};\n",
        f"static const double nff_b[NFF_M] = {{\n    {_array(f.b)}\n}};\n",
        f"static const double nff_weights[NFF_M] = {{\n    {_array(f.weights)}\n}};\n",
        f"static const double nff_output_mean = {_num(f.output_mean)};\n",
        f"static const double nff_clamp = {_num(f.clamp)};\n",
        f"static const double nff_exp_cutoff = {_num(cutoff)};\n",
        f"static const double nff_low[NFF_D] = {{\n    {_array(f.domain_low)}\n}};\n",
        f"static const double nff_high[NFF_D] = {{\n    {_array(f.domain_high)}\n}};\n",
    ]
    if f.linear:
        parts += [
            "/* linear term: sum_v (w_v - lin_shift_v) * lin_coef_v, v = x_T_M, y_T_M */\n",
            f"static const double nff_lin_shift[2] = {{ {_array(f.lin_shift)} }};\n",
            f"static const double nff_lin_coef[2] = {{ {_array(f.lin_coef)} }};\n",
        ]
    if f.variance_matrix is not None:
        parts += [
            f"static const double nff_var_threshold = {_num(f.var_threshold)};\n",
            f"static const double nff_V[NFF_M][NFF_M] = {{\n{_matrix(f.variance_matrix)}\n}};\n",
        ]
        if f.linear:
            parts.append(
                f"static const double nff_lin_basis[2][NFF_M] = {{\n{_matrix(f.lin_basis)}\n}};\n"
            )
    meta_json = json.dumps(meta, sort_keys=True, ensure_ascii=True)
    parts.append(f"static const char nff_meta_json[] =\n    {_c_string(meta_json)};\n\n")
    return "".join(parts)


def _mean_function(f: FoldedPredictor) -> str:
    """``nff_mean`` and its helpers (``templates/mean.c.in``), unrolled for this M and F."""
    m, nf = f.n_inducing, f.n_features
    # Exponents: the m-loops run over a local (provably unaliased) accumulator so they
    # vectorise at -O2; 8 features per pass keep loads/stores of a[] to F/8 passes.
    passes = []
    for p0 in range(0, nf, 8):
        terms = "\n            + ".join(
            f"g[{j}] * nff_GT[{j}][m]" for j in range(p0, min(nf, p0 + 8))
        )
        lhs = "a[m] = (nff_b[m] + c0) + " if p0 == 0 else "a[m] += "
        terms = f"({terms})" if p0 == 0 else terms
        passes.append(f"    for (m = 0; m < NFF_M; ++m) {{\n        {lhs}{terms};\n    }}\n")
    tail_sum = "".join(  # the last M % 8 terms, unrolled
        f"    acc[{j}] += nff_weights[{m - m % 8 + j}] * k[{m - m % 8 + j}];\n"
        for j in range(m % 8)
    )
    linear_mean = (
        "    y += (w[0] - nff_lin_shift[0]) * nff_lin_coef[0] + (w[1] - nff_lin_shift[1]) * nff_lin_coef[1];\n"
        if f.linear
        else ""
    )
    return _template("mean.c.in").substitute(
        periodic_features=_template("periodic_features.c.in").template if f.periodic else "",
        exponent_loops="    /* a_m = b_m - |u|^2/2 + g . G_m, 8 features per pass over a local array */\n"
        + "".join(passes),
        tail_sum=tail_sum,
        linear_mean=linear_mean,
    )


def _gen_source(spec: PredictorSpec, f: FoldedPredictor, meta: dict[str, Any], name: str) -> str:
    parts = [_constants(spec, f, meta, name), _mean_function(f)]
    if f.variance_matrix is not None:
        lin_k = _template("variance_linear.c.in").template if f.linear else ""
        parts.append(_template("variance.c.in").substitute(variance_linear=lin_k))
        variance_check = "    ood = ood || nff_variance(w, k) > nff_var_threshold;\n"
        ood_body = _template("out_of_domain_variance.c.in").template
    else:
        variance_check = ""
        ood_body = "    return !nff_finite(w) || nff_outside_box(w);"
    parts.append(
        _template("api.c.in").substitute(
            name=name, ood_body=ood_body, variance_check=variance_check
        )
    )
    parts.append(_compensation_source(spec, name))
    return "".join(parts)


def write_c_predictor(
    spec: PredictorSpec, out_dir: str | os.PathLike[str], *, name: str = "napas_ff"
) -> tuple[Path, Path]:
    """Write ``<name>.h`` and ``<name>.c`` (C99, only ``<math.h>``) into ``out_dir``.

    ``name`` is also the prefix of the generated functions (default ``napas_ff``).
    Returns ``(h_path, c_path)``; both files are written atomically.
    """
    if not _NAME_RE.match(name):
        raise NapasError(f"C predictor name must be a lower-case C identifier, got {name!r}")
    folded = fold_constants(spec)
    meta = export_meta(spec, "c", outputs=["y", "out_of_domain"], c_name=name)
    out = Path(out_dir)
    h_path = atomic_write_text(out / f"{name}.h", _gen_header(spec, meta, name))
    c_path = atomic_write_text(out / f"{name}.c", _gen_source(spec, folded, meta, name))
    return h_path, c_path


# ---------------------------------------------------------------------- compile
def find_c_compiler() -> str | None:
    """The C compiler to use: ``$CC`` if set, else ``cc``, ``gcc`` or ``clang`` on PATH."""
    env = os.environ.get("CC")
    if env:
        return shutil.which(env) or env
    for cand in ("cc", "gcc", "clang"):
        found = shutil.which(cand)
        if found:
            return found
    return None


def compile_c_predictor(
    c_path: str | os.PathLike[str],
    out_lib: str | os.PathLike[str],
    *,
    compiler: str | None = None,
    extra_flags: Sequence[str] = (),
) -> Path:
    """Build a shared library: ``cc -O3 -std=c99 -shared -fPIC [extra] -o out_lib c_path -lm``,
    written atomically; a compiler failure raises NapasError with its first message."""
    c_path = Path(c_path)
    if not c_path.is_file():
        raise NapasError(f"C predictor source {c_path} does not exist")
    cc = compiler or find_c_compiler()
    if cc is None:
        raise NapasError("no C compiler found (set $CC or install cc/gcc/clang)")
    out_lib = Path(out_lib)
    with atomic_path(out_lib) as tmp:
        cmd = [cc, "-O3", "-std=c99", "-shared", "-fPIC", *extra_flags]
        cmd += ["-o", str(tmp), str(c_path), "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        except (OSError, subprocess.TimeoutExpired) as err:
            raise NapasError(f"compiling {c_path} with {cc} failed ({err})") from None
        if proc.returncode != 0:
            msg = next(
                (ln for ln in proc.stderr.splitlines() if "error" in ln), proc.stderr.strip()
            )
            raise NapasError(f"compiling {c_path} failed (exit {proc.returncode}): {msg[:300]}")
    return out_lib


# ---------------------------------------------------------------------- ctypes wrapper
_DOUBLE_P = ctypes.POINTER(ctypes.c_double)
_INT_P = ctypes.POINTER(ctypes.c_int)
_SIGNATURES: dict[str, tuple[list[Any], Any]] = {
    "predict": ([_DOUBLE_P], ctypes.c_double),
    "out_of_domain": ([_DOUBLE_P], ctypes.c_int),
    "predict_checked": ([_DOUBLE_P, _INT_P], ctypes.c_double),
    "predict_batch": ([_DOUBLE_P, ctypes.c_long, _DOUBLE_P], None),
    "predict_checked_batch": ([_DOUBLE_P, ctypes.c_long, _DOUBLE_P, _INT_P], None),
    "meta_json": ([], ctypes.c_char_p),
}
"""Argument and result types of the generated API functions ``<name>_<key>``."""
_COMPENSATION_SIGNATURES: dict[str, tuple[list[Any], Any]] = {
    "compensation_batch": ([_DOUBLE_P, ctypes.c_long, _DOUBLE_P, _INT_P], None),
}
"""The compensation functions, bound when ``meta.json`` says ``has_compensation``."""


class CPredictor:
    """ctypes wrapper of a compiled C predictor (see :func:`compile_c_predictor`).

    ``meta`` is the embedded meta.json, checked on load (format version, input layout).
    """

    def __init__(self, lib_path: str | os.PathLike[str], *, name: str = "napas_ff") -> None:
        self.path = Path(lib_path)
        if not self.path.is_file():
            raise NapasError(f"C predictor library {self.path} does not exist")
        try:
            self._lib = ctypes.CDLL(str(self.path.resolve()))
            self._fn = {key: getattr(self._lib, f"{name}_{key}") for key in _SIGNATURES}
        except (OSError, AttributeError) as err:
            raise NapasError(
                f"C predictor library {self.path} could not be loaded ({err})"
            ) from None
        for key, (args, result) in _SIGNATURES.items():
            self._fn[key].argtypes, self._fn[key].restype = args, result
        meta = self._fn["meta_json"]()
        self.meta: dict[str, Any] = parse_meta(meta, f"C predictor library {self.path}")
        self.has_compensation = bool(self.meta.get("has_compensation", False))
        if self.has_compensation:
            for key, (args, result) in _COMPENSATION_SIGNATURES.items():
                try:
                    self._fn[key] = getattr(self._lib, f"{name}_{key}")
                except AttributeError as err:
                    raise NapasError(
                        f"C predictor library {self.path} says has_compensation but lacks"
                        f" {name}_{key} ({err})"
                    ) from None
                self._fn[key].argtypes, self._fn[key].restype = args, result

    def _one(self, w: Sequence[float] | np.ndarray) -> Any:
        """One input of 8 values as a ``double *``."""
        vals = np.ascontiguousarray(np.asarray(w, dtype=np.float64).ravel())
        if vals.shape != (N_INPUTS,):
            raise NapasError(
                f"C predictor {self.path} expects {N_INPUTS} inputs, got shape {np.shape(w)}"
            )
        return vals.ctypes.data_as(_DOUBLE_P)  # the pointer keeps vals alive

    def predict(self, w: Sequence[float] | np.ndarray) -> float:
        """Clamped prediction for one input of 8 values."""
        return float(self._fn["predict"](self._one(w)))

    def out_of_domain(self, w: Sequence[float] | np.ndarray) -> bool:
        """Out-of-domain flag for one input of 8 values."""
        return bool(self._fn["out_of_domain"](self._one(w)))

    def predict_batch(self, w: Any) -> np.ndarray:
        """Clamped predictions (B,) for inputs (B, 8) in one C call."""
        arr = input_rows(w, f"C predictor {self.path}")
        out = np.empty(arr.shape[0], dtype=np.float64)
        self._fn["predict_batch"](
            arr.ctypes.data_as(_DOUBLE_P), arr.shape[0], out.ctypes.data_as(_DOUBLE_P)
        )
        return out

    def predict_checked_batch(self, w: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(y, out_of_domain)`` for inputs (B, 8) in one C call."""
        arr = input_rows(w, f"C predictor {self.path}")
        return self._checked_batch("predict_checked_batch", arr, (arr.shape[0],))

    def compensation_checked_batch(self, ref: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(u_comp (B, 6), out_of_domain (B,))`` for reference signals (B, 24), one C call."""
        if not self.has_compensation:
            raise NapasError(f"C predictor {self.path} was exported without a compensation")
        arr = reference_rows(ref, f"C predictor {self.path}")
        return self._checked_batch("compensation_batch", arr, (arr.shape[0], N_AXES))

    def _checked_batch(
        self, key: str, arr: np.ndarray, out_shape: tuple[int, ...]
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(out, out_of_domain)`` of a batch entry point ``f(rows, n, out, ood)``."""
        out = np.empty(out_shape, dtype=np.float64)
        ood = np.empty(arr.shape[0], dtype=np.intc)
        self._fn[key](
            arr.ctypes.data_as(_DOUBLE_P),
            arr.shape[0],
            out.ctypes.data_as(_DOUBLE_P),
            ood.ctypes.data_as(_INT_P),
        )
        return out, ood.astype(bool)
