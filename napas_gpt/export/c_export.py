"""C99 export of the GP posterior-mean predictor, plus a ctypes wrapper for testing.

:func:`write_c_predictor` writes ``napas_ff.h`` / ``napas_ff.c``: every constant as a
``static const double`` array printed with ``%.17g`` (round-trip exact), only
``<math.h>``, no allocation, no globals written. The generated API (prefix ``napas_ff``)::

    double napas_ff_predict(const double w[8]);          /* clamped F_z [N]           */
    int    napas_ff_out_of_domain(const double w[8]);     /* 1: do not trust the model */
    double napas_ff_predict_checked(const double w[8], int *out_of_domain);
    void   napas_ff_predict_batch(const double *w, long n, double *out);
    void   napas_ff_predict_checked_batch(const double *w, long n, double *out, int *ood);
    const char *napas_ff_meta_json(void);                /* the meta.json, as text    */

``w`` is in the canonical input order (see the header comment), SI units. The output is
clamped to ``+-NAPAS_FF_CLAMP``; a non-finite input gives 0 and is out of domain. "Out of
domain" means outside the training box, non-finite, or (with a variance matrix) latent
predictive std above the exported threshold -- the same rule as the torch predictors.

Speed: the exponent of every inducing point is ``b_m + g(w) . G_m - |u|^2 / 2`` with the
24 features ``g`` computed once, ``G`` stored feature-major so the inner loop runs over
inducing points, then one ``exp`` per inducing point and a weighted sum with 8 partial
sums. ``exp``, ``sin`` and ``cos`` are inlined, branch-free polynomial versions (range
reduction + Taylor polynomial, about 2 ulp; see the generated comments), so every loop
over inducing points vectorises (at ``-O3``; at ``-O2`` the ``exp`` loop stays scalar).
Exponents below ``log(sigma1^2) - 40`` give 0: those terms are below
``4e-18 sigma1^2 |weight|``, far under double rounding of the sum.

:func:`compile_c_predictor` builds a shared library with the system compiler
(``cc -O3 -std=c99 -shared -fPIC ... -lm``) and :class:`CPredictor` calls it via ctypes.
For the machine it runs on, ``extra_flags=["-march=native", "-ffp-contract=fast"]`` (FMA)
is about 3-4x faster; the default build is portable. Built with ``-fopenmp`` as well, the
two batch functions spread their rows over the OpenMP threads (``OMP_NUM_THREADS``; from
512 rows on), each row bitwise equal to the single-sample call. Loading a shared library runs native
code: load only libraries you built yourself.
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from napas_gpt.data.dataset import INPUT_NAMES, INPUT_UNITS
from napas_gpt.errors import NapasError
from napas_gpt.export.folded import FoldedPredictor, fold_constants
from napas_gpt.export.meta import export_meta, parse_meta
from napas_gpt.export.spec import N_INPUTS, PredictorSpec
from napas_gpt.io import atomic_path, atomic_write_text

EXP_CUTOFF = 40.0
"""Exponents below ``log(outputscale) - EXP_CUTOFF`` are skipped in C (term < 4.3e-18)."""

_NAME_RE = re.compile(r"^[a-z_][a-z0-9_]*$")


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
def _gen_header(spec: PredictorSpec, meta: dict[str, Any], name: str) -> str:
    up = name.upper()
    guard = f"{up}_H"
    names = ", ".join(f'"{n}"' for n in INPUT_NAMES)
    units = ", ".join(f'"{u}"' for u in INPUT_UNITS)
    return f"""{_header_comment(spec, meta, name)}
#ifndef {guard}
#define {guard}

#define {up}_FORMAT_VERSION {meta["format_version"]}
#define {up}_N_INPUTS {N_INPUTS}
#define {up}_N_INDUCING {spec.n_inducing}
#define {up}_KERNEL {_c_string(spec.kernel, " ")}
#define {up}_MODEL {_c_string(str(meta["model"]), " ")}
#define {up}_PACKAGE_VERSION {_c_string(str(meta["package_version"]), " ")}
#define {up}_DATASET_SHA256 {_c_string(str(meta["dataset_sha256"]), " ")}
#define {up}_CLAMP {_num(spec.clamp)}
#define {up}_HAS_VARIANCE {1 if spec.has_variance else 0}
#define {up}_INPUT_NAMES {{{names}}}
#define {up}_INPUT_UNITS {{{units}}}

#ifdef __cplusplus
extern "C" {{
#endif

/* Clamped prediction F_z [N] for one input w[8] (0 for a non-finite input). */
double {name}_predict(const double w[{N_INPUTS}]);

/* 1 if w is outside the training domain (box, non-finite, or std threshold), else 0. */
int {name}_out_of_domain(const double w[{N_INPUTS}]);

/* Prediction and out-of-domain flag in one pass (out_of_domain may be NULL). */
double {name}_predict_checked(const double w[{N_INPUTS}], int *out_of_domain);

/* n row-major inputs w[n][8] -> out[n]. Built with -fopenmp, the two batch functions share
 * the rows out over OpenMP threads from 512 rows on (each row bitwise a single call); keep
 * OpenMP out of hard real-time builds. */
void {name}_predict_batch(const double *w, long n, double *out);

/* n row-major inputs -> out[n] and ood[n] (either output may be NULL). */
void {name}_predict_checked_batch(const double *w, long n, double *out, int *ood);

/* The exported meta.json (format version, kernel, units, ...) as a C string. */
const char *{name}_meta_json(void);

#ifdef __cplusplus
}}
#endif

#endif /* {guard} */
"""


def _gen_source(spec: PredictorSpec, f: FoldedPredictor, meta: dict[str, Any], name: str) -> str:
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

    periodic_feats = (
        """    /* cos and sin of theta without calls or branches (vectorised over v): theta =
     * k pi/2 + r, k = round(theta 2/pi) by the shifter, r by Cody-Waite (pi/2 = hi + lo, hi
     * with 33 bits: exact for |k| < 2^20), |r| <= pi/4, Taylor polynomials of degree 17
     * (sin) and 16 (cos), truncation < 3e-18; the quadrant k mod 4 swaps and negates. */
    for (v = 0; v < NFF_D; ++v) {
        const double th = (w[v] - nff_input_mean[v]) * nff_omega;
        nff_bits t;
        double kf, r, r2, sr, cr, sv, cv;
        unsigned long long q;
        t.d = th * 0.63661977236758134308 + 6755399441055744.0;
        kf = t.d - 6755399441055744.0;
        q = t.u & 3ULL;
        r = (th - kf * 1.57079632673412561417) - kf * 6.07710050650619224932e-11;
        r2 = r * r;
        sr = -1.0 / 355687428096000.0;
        sr = sr * r2 + 1.0 / 1307674368000.0;
        sr = sr * r2 - 1.0 / 6227020800.0;
        sr = sr * r2 + 1.0 / 39916800.0;
        sr = sr * r2 - 1.0 / 362880.0;
        sr = sr * r2 + 1.0 / 5040.0;
        sr = sr * r2 - 1.0 / 120.0;
        sr = sr * r2 + 1.0 / 6.0;
        sr = r - (r * r2) * sr;
        cr = 1.0 / 20922789888000.0;
        cr = cr * r2 - 1.0 / 87178291200.0;
        cr = cr * r2 + 1.0 / 479001600.0;
        cr = cr * r2 - 1.0 / 3628800.0;
        cr = cr * r2 + 1.0 / 40320.0;
        cr = cr * r2 - 1.0 / 720.0;
        cr = cr * r2 + 1.0 / 24.0;
        cr = (1.0 - 0.5 * r2) + (r2 * r2) * cr;
        sv = (q & 1ULL) ? cr : sr;
        cv = (q & 1ULL) ? sr : cr;
        g[NFF_D + v] = ((q + 1ULL) & 2ULL) ? -cv : cv;
        g[2 * NFF_D + v] = (q & 2ULL) ? -sv : sv;
    }
"""
        if f.periodic
        else ""
    )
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
    exponent_loops = (
        "    /* a_m = b_m - |u|^2/2 + g . G_m, 8 features per pass over a local array */\n"
        + "".join(passes)
    )
    tail_sum = "".join(  # the last M % 8 terms, unrolled
        f"    acc[{j}] += nff_weights[{m - m % 8 + j}] * k[{m - m % 8 + j}];\n"
        for j in range(m % 8)
    )
    linear_mean = (
        "    y += (w[0] - nff_lin_shift[0]) * nff_lin_coef[0] + (w[1] - nff_lin_shift[1]) * nff_lin_coef[1];\n"
        if f.linear
        else ""
    )
    parts.append(
        f"""static int nff_finite(const double w[NFF_D])
{{
    int v;
    for (v = 0; v < NFF_D; ++v) {{
        if (!isfinite(w[v])) {{
            return 0;
        }}
    }}
    return 1;
}}

static int nff_outside_box(const double w[NFF_D])
{{
    int v;
    for (v = 0; v < NFF_D; ++v) {{
        if (!(w[v] >= nff_low[v] && w[v] <= nff_high[v])) {{
            return 1;
        }}
    }}
    return 0;
}}

static double nff_clamp_output(double y)
{{
    if (y != y) {{
        return 0.0;
    }}
    if (y > nff_clamp) {{
        return nff_clamp;
    }}
    if (y < -nff_clamp) {{
        return -nff_clamp;
    }}
    return y;
}}

/* The m-loops vectorise only if nff_exp is inlined into them: a compiler that declines
 * (other callers, a larger translation unit, LTO) would leave one scalar call per
 * inducing point, about 4x slower. C99 inline is a hint; GCC and clang are told. */
#if defined(__GNUC__) || defined(__clang__)
#define NFF_INLINE inline __attribute__((always_inline))
#else
#define NFF_INLINE inline
#endif

/* Bit pattern of a double (C99 union type punning; no <stdint.h>, no <string.h>). */
typedef union {{
    double d;
    unsigned long long u;
}} nff_bits;

/* exp(a) for a in [nff_exp_cutoff, NFF_EXP_MAX], branch-free so the m-loop vectorises:
 * a = n ln2 + r (n = round(a / ln2) by the 1.5 * 2^52 shifter, Cody-Waite ln2 = hi + lo),
 * |r| <= ln2 / 2, exp(r) by its degree-13 Taylor polynomial (truncation < 5e-18
 * relative), times 2^n built in the exponent bits. About 2 ulp; no errno, no tables. */
static NFF_INLINE double nff_exp(double a)
{{
    const double shifter = 6755399441055744.0; /* 1.5 * 2^52 */
    nff_bits t;
    double n, r, p;
    t.d = a * 1.4426950408889634 + shifter; /* low mantissa bits = n (two's complement) */
    n = t.d - shifter;
    r = (a - n * 0.693147180369123816490) - n * 1.90821492927058770002e-10;
    p = 1.0 / 6227020800.0;
    p = p * r + 1.0 / 479001600.0;
    p = p * r + 1.0 / 39916800.0;
    p = p * r + 1.0 / 3628800.0;
    p = p * r + 1.0 / 362880.0;
    p = p * r + 1.0 / 40320.0;
    p = p * r + 1.0 / 5040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    t.u = (t.u + 1023ULL) << 52; /* 2^n: biased exponent n + 1023 in bits 52..62 */
    return p * t.d;
}}

/* Raw posterior mean for a finite input; k[m] receives exp(a_m) (0 below the cutoff). */
static double nff_mean(const double w[NFF_D], double k[NFF_M])
{{
    double g[NFF_F];
    double a[NFF_M];
    double acc[8] = {{0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0}};
    double c0 = 0.0;
    double y;
    int v, m, j;
    for (v = 0; v < NFF_D; ++v) {{
        const double u = (w[v] - nff_rbf_shift[v]) * nff_rbf_inv[v];
        g[v] = u;
        c0 -= 0.5 * u * u;
    }}
{periodic_feats}{exponent_loops}    /* exp without branches or calls (vectorised); below the cutoff the term is 0 */
    for (m = 0; m < NFF_M; ++m) {{
        const double am = a[m];
        const double ac = am > nff_exp_cutoff ? (am < NFF_EXP_MAX ? am : NFF_EXP_MAX) : nff_exp_cutoff;
        const double e = nff_exp(ac);
        k[m] = am > nff_exp_cutoff ? e : 0.0;
    }}
    /* sum_m weights_m k_m with 8 partial sums (vectorised; the order is fixed) */
    for (m = 0; m + 8 <= NFF_M; m += 8) {{
        for (j = 0; j < 8; ++j) {{
            acc[j] += nff_weights[m + j] * k[m + j];
        }}
    }}
{tail_sum}    y = ((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7]));
    y += nff_output_mean;
{linear_mean}    return y;
}}
"""
    )
    if f.variance_matrix is not None:
        lin_k = (
            """    {
        const double d0 = w[0] - nff_lin_shift[0];
        const double d1 = w[1] - nff_lin_shift[1];
        for (m = 0; m < NFF_M; ++m) {
            k[m] += d0 * nff_lin_basis[0][m] + d1 * nff_lin_basis[1][m];
        }
    }
"""
            if f.linear
            else ""
        )
        parts.append(
            f"""
/* Latent predictive variance k^T V k; k is the full kernel vector (overwritten). */
static double nff_variance(const double w[NFF_D], double k[NFF_M])
{{
    double t[NFF_M];
    double var = 0.0;
    int i, m;
{lin_k}    for (m = 0; m < NFF_M; ++m) {{
        t[m] = 0.0;
    }}
    for (i = 0; i < NFF_M; ++i) {{ /* t = V^T k, row by row (vectorisable axpy) */
        const double ki = k[i];
        if (ki != 0.0) {{
            for (m = 0; m < NFF_M; ++m) {{
                t[m] += ki * nff_V[i][m];
            }}
        }}
    }}
    for (m = 0; m < NFF_M; ++m) {{
        var += t[m] * k[m];
    }}
    (void)w;
    return var;
}}
"""
        )
        variance_check = "    ood = ood || nff_variance(w, k) > nff_var_threshold;\n"
        ood_body = """    double k[NFF_M];
    if (!nff_finite(w) || nff_outside_box(w)) {
        return 1;
    }
    (void)nff_mean(w, k);
    return nff_variance(w, k) > nff_var_threshold;"""
    else:
        variance_check = ""
        ood_body = "    return !nff_finite(w) || nff_outside_box(w);"
    parts.append(
        f"""
double {name}_predict(const double w[NFF_D])
{{
    double k[NFF_M];
    if (!nff_finite(w)) {{
        return 0.0;
    }}
    return nff_clamp_output(nff_mean(w, k));
}}

int {name}_out_of_domain(const double w[NFF_D])
{{
{ood_body}
}}

double {name}_predict_checked(const double w[NFF_D], int *out_of_domain)
{{
    double k[NFF_M];
    double y;
    int ood;
    if (!nff_finite(w)) {{
        if (out_of_domain) {{
            *out_of_domain = 1;
        }}
        return 0.0;
    }}
    ood = nff_outside_box(w);
    y = nff_mean(w, k);
{variance_check}    if (out_of_domain) {{
        *out_of_domain = ood;
    }}
    return nff_clamp_output(y);
}}

/* Built with OpenMP (-fopenmp), the batch functions share the rows out over its threads
 * (OMP_NUM_THREADS) from NFF_OMP_MIN_ROWS rows on; without it they run serially. Each
 * row's arithmetic is that of the single-sample call either way (bitwise equal). */
#define NFF_OMP_MIN_ROWS 512

void {name}_predict_batch(const double *w, long n, double *out)
{{
    long i;
#ifdef _OPENMP
#pragma omp parallel for schedule(static) if (n >= NFF_OMP_MIN_ROWS)
#endif
    for (i = 0; i < n; ++i) {{
        out[i] = {name}_predict(w + NFF_D * i);
    }}
}}

void {name}_predict_checked_batch(const double *w, long n, double *out, int *ood)
{{
    long i;
#ifdef _OPENMP
#pragma omp parallel for schedule(static) if (n >= NFF_OMP_MIN_ROWS)
#endif
    for (i = 0; i < n; ++i) {{
        int flag;
        const double y = {name}_predict_checked(w + NFF_D * i, &flag);
        if (out) {{
            out[i] = y;
        }}
        if (ood) {{
            ood[i] = flag;
        }}
    }}
}}

const char *{name}_meta_json(void)
{{
    return nff_meta_json;
}}
"""
    )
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
    """Build a shared library: ``cc -O3 -std=c99 -shared -fPIC [extra] -o out_lib c_path -lm``.

    The library is written atomically. ``extra_flags`` (e.g. ``["-march=native",
    "-ffp-contract=fast"]`` for the build machine's vector units and FMA) are passed
    through after the defaults. Compiler failures raise NapasError with the first
    compiler message.
    """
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


class CPredictor:
    """ctypes wrapper of a compiled C predictor (see :func:`compile_c_predictor`).

    ``meta`` is the embedded meta.json, checked on load (format version, input layout).
    """

    def __init__(self, lib_path: str | os.PathLike[str], *, name: str = "napas_ff") -> None:
        self.path = Path(lib_path)
        if not self.path.is_file():
            raise NapasError(f"C predictor library {self.path} does not exist")
        try:
            lib = ctypes.CDLL(str(self.path.resolve()))
            self._predict = getattr(lib, f"{name}_predict")
            self._ood = getattr(lib, f"{name}_out_of_domain")
            self._checked = getattr(lib, f"{name}_predict_checked")
            self._batch = getattr(lib, f"{name}_predict_batch")
            self._checked_batch = getattr(lib, f"{name}_predict_checked_batch")
            meta_fn = getattr(lib, f"{name}_meta_json")
        except (OSError, AttributeError) as err:
            raise NapasError(
                f"C predictor library {self.path} could not be loaded ({err})"
            ) from None
        self._lib = lib
        self._predict.argtypes = [_DOUBLE_P]
        self._predict.restype = ctypes.c_double
        self._ood.argtypes = [_DOUBLE_P]
        self._ood.restype = ctypes.c_int
        self._checked.argtypes = [_DOUBLE_P, _INT_P]
        self._checked.restype = ctypes.c_double
        self._batch.argtypes = [_DOUBLE_P, ctypes.c_long, _DOUBLE_P]
        self._batch.restype = None
        self._checked_batch.argtypes = [_DOUBLE_P, ctypes.c_long, _DOUBLE_P, _INT_P]
        self._checked_batch.restype = None
        meta_fn.argtypes = []
        meta_fn.restype = ctypes.c_char_p
        self.meta: dict[str, Any] = parse_meta(meta_fn(), f"C predictor library {self.path}")

    def _one(self, w: Sequence[float] | np.ndarray) -> np.ndarray:
        vals = np.ascontiguousarray(np.asarray(w, dtype=np.float64).ravel())
        if vals.shape != (N_INPUTS,):
            raise NapasError(
                f"C predictor {self.path} expects {N_INPUTS} inputs, got shape {np.shape(w)}"
            )
        return vals

    def predict(self, w: Sequence[float] | np.ndarray) -> float:
        """Clamped prediction for one input of 8 values."""
        vals = self._one(w)
        return float(self._predict(vals.ctypes.data_as(_DOUBLE_P)))

    def out_of_domain(self, w: Sequence[float] | np.ndarray) -> bool:
        """Out-of-domain flag for one input of 8 values."""
        vals = self._one(w)
        return bool(self._ood(vals.ctypes.data_as(_DOUBLE_P)))

    def _rows(self, w: Any) -> np.ndarray:
        arr = np.ascontiguousarray(np.asarray(w, dtype=np.float64))
        if arr.ndim != 2 or arr.shape[1] != N_INPUTS:
            raise NapasError(
                f"C predictor {self.path} expects inputs of shape (B, {N_INPUTS}), got {arr.shape}"
            )
        return arr

    def predict_batch(self, w: Any) -> np.ndarray:
        """Clamped predictions (B,) for inputs (B, 8) in one C call."""
        arr = self._rows(w)
        out = np.empty(arr.shape[0], dtype=np.float64)
        self._batch(arr.ctypes.data_as(_DOUBLE_P), arr.shape[0], out.ctypes.data_as(_DOUBLE_P))
        return out

    def predict_checked_batch(self, w: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(y, out_of_domain)`` for inputs (B, 8) in one C call."""
        arr = self._rows(w)
        out = np.empty(arr.shape[0], dtype=np.float64)
        ood = np.empty(arr.shape[0], dtype=np.intc)
        self._checked_batch(
            arr.ctypes.data_as(_DOUBLE_P),
            arr.shape[0],
            out.ctypes.data_as(_DOUBLE_P),
            ood.ctypes.data_as(_INT_P),
        )
        return out, ood.astype(bool)
