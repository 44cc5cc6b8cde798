/* _rigidfit: the least-squares rigid fit of a marker cluster, batched over frames (see daemon/stages/model/rigid.py, fit).
 *
 * fit(reference, measured, min_markers, collinear_mm) -> bytearray
 *
 * One pass over the frames, without the interpreter lock. In each frame the markers whose three coordinates are all
 * finite are seen; with fewer than max(min_markers, 3) of them the frame gets no fit. Otherwise the seen markers'
 * centroids c' (reference, LCS) and c (measured, GCS) are taken out, q = p' − c', d = p − c, and two symmetric
 * eigenproblems are solved by cyclic Jacobi (each rotation zeroes one off-diagonal pair, Golub & Van Loan's
 * sym.schur2; the sweeps stop when every off-diagonal entry is negligible beside both diagonal entries of its pair,
 * which for 3×3 and 4×4 takes 3 to 5 sweeps and leaves the eigenvalues and eigenvectors to rounding, as LAPACK's):
 *
 * - the scatter Σ q qᵀ (3×3): the sum of its two smaller eigenvalues over the count is the seen markers' mean square
 *   distance from their best-fit line; below collinear_mm² they fix no rotation about that line and the frame gets
 *   no fit (the trace less the Frobenius norm bounds that sum from below, and decides without the eigenvalues where
 *   it clears collinear_mm² by more than its rounding: markers tens of mm off their line, as a segment's are);
 * - Horn's (1987) symmetric 4×4 matrix of S = Σ q dᵀ: its top eigenvector is the unit quaternion [w, x, y, z] of the
 *   rotation Q maximising Σ d · Q q, always proper; R = Qᵀ is built from the products of its components (either sign
 *   of the eigenvector gives the same R), and O = c − Rᵀ c'.
 *
 * The residual is the RMS over the seen markers of |Rᵀ p' + O − p| (mm). The result is 13 F float64, field after
 * field: R (F × 9, row-major), O (F × 3) and the residual (F); all NaN in a frame with no fit. A bytearray, so that
 * NumPy's views of it are writable.
 *
 * quaternions(R, O) -> bytearray
 *
 * The unit quaternions [w, x, y, z] of Rᵀ (LCS → GCS) of F poses, R (F, 3, 3) and O (F, 3), by Shepperd's method, as
 * SciPy's Rotation.from_matrix: of the four ways to build the quaternion from M = Rᵀ's entries, each frame takes the
 * one whose pivot (4w², 4x², 4y² or 4z², the first of the largest) is largest, then scales it to unit length with
 * w ≥ 0. F × 4 float64; NaN where R or O has an entry that is not finite (the pose is unknown).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <math.h>
#include <string.h>

#include "../../core/_arrays.h"
#include "../../core/_module.h"

#define FIELDS 13      /* per frame: R (9), O (3), residual */
#define MAX_SWEEPS 30  /* a guard: 3 to 5 sweeps are needed */

/* ---- the symmetric eigenproblem ---------------------------------------------------------------------------------- */

/* The rotation in the plane (p, q) that zeroes a[p][q] (Golub & Van Loan's sym.schur2): c = cos θ, s = sin θ and
 * t = tan θ, the smaller root of t² + 2τt − 1 = 0 with τ = (aqq − app) / (2 apq); where τ² would overflow, or t is
 * 1/(2τ) to rounding, that. 0 where a[p][q] is negligible: 100 times it adds nothing to either diagonal entry of its
 * pair (Numerical Recipes' test), or it is below `tiny` (a pair of zero diagonal entries); else 1. */
typedef struct {
    int p, q;
    double c, s, t;
} Rotation;

static int plan(const double a[4][4], double tiny, Rotation *r)
{
    const double apq = a[r->p][r->q], app = a[r->p][r->p], aqq = a[r->q][r->q], g = 100.0 * fabs(apq);
    const double h = aqq - app;
    if ((fabs(app) + g == fabs(app) && fabs(aqq) + g == fabs(aqq)) || fabs(apq) <= tiny)
        return 0;
    if (fabs(h) + g == fabs(h))
        r->t = apq / h;
    else {
        const double tau = 0.5 * h / apq;
        r->t = 1.0 / (fabs(tau) + sqrt(1.0 + tau * tau));
        if (tau < 0.0)
            r->t = -r->t;
    }
    r->c = 1.0 / sqrt(1.0 + r->t * r->t);
    r->s = r->t * r->c;
    return 1;
}

/* a ← Jᵀ a J and v ← v J for the rotation J of `r`. */
static void rotate(double a[4][4], double v[4][4], int n, const Rotation *r)
{
    const int p = r->p, q = r->q;
    const double c = r->c, s = r->s, apq = a[p][q];
    int k;
    a[p][p] -= r->t * apq;
    a[q][q] += r->t * apq;
    a[p][q] = a[q][p] = 0.0;
    for (k = 0; k < n; k++) {
        if (k != p && k != q) {
            const double akp = a[k][p], akq = a[k][q];
            a[k][p] = a[p][k] = c * akp - s * akq;
            a[k][q] = a[q][k] = s * akp + c * akq;
        }
        if (v != NULL) {
            const double vkp = v[k][p], vkq = v[k][q];
            v[k][p] = c * vkp - s * vkq;
            v[k][q] = s * vkp + c * vkq;
        }
    }
}

/* Cyclic Jacobi on the symmetric n×n matrix a (n = 3 or 4, both triangles filled), in place: on return its diagonal
 * holds the eigenvalues and, unless v is NULL, the columns of v the orthonormal eigenvectors. Each sweep rotates every
 * pair (p, q) once, until a sweep finds every off-diagonal entry negligible (plan). For 4×4 the sweep goes in rounds
 * of two disjoint pairs, (0, 1) and (2, 3), then (0, 2) and (1, 3), then (0, 3) and (1, 2): a rotation leaves the
 * other pair's entries as they were, so both are planned at once, their square roots and divisions overlapping. */
static void jacobi(double a[4][4], int n, double v[4][4])
{
    static const int pairs[2][6][2] = {{{0, 1}, {0, 2}, {1, 2}}, {{0, 1}, {2, 3}, {0, 2}, {1, 3}, {0, 3}, {1, 2}}};
    const int per_round = n == 4 ? 2 : 1, count = n == 4 ? 6 : 3;
    double scale = 0.0, tiny;
    int i, j, sweep;

    for (i = 0; i < n; i++)
        for (j = 0; j < n; j++)
            if (fabs(a[i][j]) > scale)
                scale = fabs(a[i][j]);
    tiny = DBL_EPSILON * DBL_EPSILON * scale;
    if (v != NULL)
        for (i = 0; i < n; i++)
            for (j = 0; j < n; j++)
                v[i][j] = i == j ? 1.0 : 0.0;
    for (sweep = 0; sweep < MAX_SWEEPS; sweep++) {
        int rotated = 0;
        for (i = 0; i < count; i += per_round) {
            Rotation r[2];
            int go[2];
            for (j = 0; j < per_round; j++) {
                r[j].p = pairs[n - 3][i + j][0];
                r[j].q = pairs[n - 3][i + j][1];
                go[j] = plan(a, tiny, &r[j]);
            }
            for (j = 0; j < per_round; j++) {
                if (go[j]) {
                    rotate(a, v, n, &r[j]);
                    rotated = 1;
                } else
                    a[r[j].p][r[j].q] = a[r[j].q][r[j].p] = 0.0;
            }
        }
        if (!rotated)
            return;
    }
}

/* ---- one frame --------------------------------------------------------------------------------------------------- */

static inline int seen(const double *p)
{
    return isfinite(p[0]) && isfinite(p[1]) && isfinite(p[2]);
}

/* The fit of one frame: `ref` and `meas` N × 3 (NaN where unseen) → R (9), O (3) and *residual; 0 where the frame
 * gets no fit (the outputs untouched), else 1. */
static int fit_frame(const double *ref, const double *meas, Py_ssize_t n, Py_ssize_t min_count, double collinear2,
                     double *R, double *O, double *residual)
{
    double cr[3] = {0.0, 0.0, 0.0}, cm[3] = {0.0, 0.0, 0.0}, A[4][4], S[3][3], N[4][4], V[4][4];
    double w, x, y, z, unit, trace, norm2, off_line, sum2 = 0.0;
    Py_ssize_t count = 0, m;
    int i, j, top;

    for (m = 0; m < n; m++)
        if (seen(meas + 3 * m)) {
            count++;
            for (i = 0; i < 3; i++) {
                cr[i] += ref[3 * m + i];
                cm[i] += meas[3 * m + i];
            }
        }
    if (count < min_count)
        return 0;
    for (i = 0; i < 3; i++) {
        cr[i] /= (double)count;
        cm[i] /= (double)count;
    }
    memset(A, 0, sizeof A);
    memset(S, 0, sizeof S);
    for (m = 0; m < n; m++)
        if (seen(meas + 3 * m)) {
            double q[3], d[3];
            for (i = 0; i < 3; i++) {
                q[i] = ref[3 * m + i] - cr[i];
                d[i] = meas[3 * m + i] - cm[i];
            }
            for (i = 0; i < 3; i++)
                for (j = 0; j < 3; j++) {
                    A[i][j] += q[i] * q[j];
                    S[i][j] += q[i] * d[j];
                }
        }

    /* The markers' mean square distance from their best-fit line, the sum of the two smaller eigenvalues of Σ q qᵀ
     * over the count, is at least (tr − |Σ q qᵀ|_F) / count, as the largest eigenvalue of a positive semi-definite
     * matrix is at most its Frobenius norm. Where that bound clears collinear² by more than its rounding (a
     * segment's markers, tens of mm off their line), it decides; else the eigenvalues do. */
    trace = A[0][0] + A[1][1] + A[2][2];
    norm2 = A[0][0] * A[0][0] + A[1][1] * A[1][1] + A[2][2] * A[2][2] +
            2.0 * (A[0][1] * A[0][1] + A[0][2] * A[0][2] + A[1][2] * A[1][2]);
    if (!(trace - sqrt(norm2) - 32.0 * DBL_EPSILON * trace >= collinear2 * (double)count)) {
        jacobi(A, 3, NULL);
        off_line = A[0][0] + A[1][1] + A[2][2] - fmax(A[0][0], fmax(A[1][1], A[2][2]));
        if (!(off_line / (double)count >= collinear2))
            return 0;
    }

    /* Horn's matrix: N00 = tr S, Nii = Sii − Sjj − Skk, N0i = Sjk − Skj, Nij = Sij + Sji ((i, j, k) cyclic). */
    N[0][0] = S[0][0] + S[1][1] + S[2][2];
    N[1][1] = S[0][0] - S[1][1] - S[2][2];
    N[2][2] = S[1][1] - S[0][0] - S[2][2];
    N[3][3] = S[2][2] - S[0][0] - S[1][1];
    N[0][1] = N[1][0] = S[1][2] - S[2][1];
    N[0][2] = N[2][0] = S[2][0] - S[0][2];
    N[0][3] = N[3][0] = S[0][1] - S[1][0];
    N[1][2] = N[2][1] = S[0][1] + S[1][0];
    N[2][3] = N[3][2] = S[1][2] + S[2][1];
    N[3][1] = N[1][3] = S[2][0] + S[0][2];
    jacobi(N, 4, V);
    top = 0;
    for (i = 1; i < 4; i++)
        if (N[i][i] > N[top][top])
            top = i;
    w = V[0][top];
    x = V[1][top];
    y = V[2][top];
    z = V[3][top];
    unit = 1.0 / (w * w + x * x + y * y + z * z); /* 1 to rounding */

    /* R = Qᵀ, Q the rotation of the quaternion: Qii = w² + i² − j² − k², Qij = 2 (i j − w k), Qji = 2 (i j + w k). */
    R[0] = unit * (w * w + x * x - y * y - z * z);
    R[4] = unit * (w * w - x * x + y * y - z * z);
    R[8] = unit * (w * w - x * x - y * y + z * z);
    R[1] = 2.0 * unit * (x * y + w * z); /* R01 = Q10 */
    R[3] = 2.0 * unit * (x * y - w * z);
    R[2] = 2.0 * unit * (x * z - w * y); /* R02 = Q20 */
    R[6] = 2.0 * unit * (x * z + w * y);
    R[5] = 2.0 * unit * (y * z + w * x); /* R12 = Q21 */
    R[7] = 2.0 * unit * (y * z - w * x);
    for (j = 0; j < 3; j++)
        O[j] = cm[j] - (R[j] * cr[0] + R[3 + j] * cr[1] + R[6 + j] * cr[2]);

    /* Rᵀ p' + O − p = Rᵀ q − d. */
    for (m = 0; m < n; m++)
        if (seen(meas + 3 * m))
            for (j = 0; j < 3; j++) {
                const double e = R[j] * (ref[3 * m] - cr[0]) + R[3 + j] * (ref[3 * m + 1] - cr[1]) +
                                 R[6 + j] * (ref[3 * m + 2] - cr[2]) - (meas[3 * m + j] - cm[j]);
                sum2 += e * e;
            }
    *residual = sqrt(sum2 / (double)count);
    return 1;
}

/* All F frames of `meas` (F × N × 3) against `ref` (N × 3) into `out` (13 F, as the module's comment says). */
static void fit_frames(const double *ref, const double *meas, Py_ssize_t frames, Py_ssize_t n, Py_ssize_t min_count,
                       double collinear2, double *out)
{
    double *R = out, *O = out + 9 * frames, *residual = out + 12 * frames;
    Py_ssize_t f;
    int i;

    for (f = 0; f < frames; f++)
        if (!fit_frame(ref, meas + 3 * n * f, n, min_count, collinear2, R + 9 * f, O + 3 * f, residual + f)) {
            for (i = 0; i < 9; i++)
                R[9 * f + i] = NAN;
            for (i = 0; i < 3; i++)
                O[3 * f + i] = NAN;
            residual[f] = NAN;
        }
}

/* Shepperd's quaternions (module comment) of F rotations R (F × 9, row-major, GCS → LCS) into q (F × 4). */
static void shepperd(const double *R, const double *O, Py_ssize_t frames, double *q)
{
    for (Py_ssize_t f = 0; f < frames; f++, R += 9, O += 3, q += 4) {
        int known = isfinite(O[0]) && isfinite(O[1]) && isfinite(O[2]);
        for (int i = 0; i < 9; i++)
            known = known && isfinite(R[i]);
        if (!known) {
            q[0] = q[1] = q[2] = q[3] = NAN;
            continue;
        }
#define M(i, j) R[3 * (j) + (i)] /* M = Rᵀ */
        const double pivots[4] = {1 + M(0, 0) + M(1, 1) + M(2, 2), 1 + M(0, 0) - M(1, 1) - M(2, 2),
                                  1 - M(0, 0) + M(1, 1) - M(2, 2), 1 - M(0, 0) - M(1, 1) + M(2, 2)};
        int p = 0;
        for (int k = 1; k < 4; k++)
            if (pivots[k] > pivots[p])
                p = k;
        double v[4];
        switch (p) { /* 4 × the pivot component × q */
        case 0:
            v[0] = pivots[0], v[1] = M(2, 1) - M(1, 2), v[2] = M(0, 2) - M(2, 0), v[3] = M(1, 0) - M(0, 1);
            break;
        case 1:
            v[0] = M(2, 1) - M(1, 2), v[1] = pivots[1], v[2] = M(0, 1) + M(1, 0), v[3] = M(0, 2) + M(2, 0);
            break;
        case 2:
            v[0] = M(0, 2) - M(2, 0), v[1] = M(0, 1) + M(1, 0), v[2] = pivots[2], v[3] = M(1, 2) + M(2, 1);
            break;
        default:
            v[0] = M(1, 0) - M(0, 1), v[1] = M(0, 2) + M(2, 0), v[2] = M(1, 2) + M(2, 1), v[3] = pivots[3];
        }
#undef M
        const double scale = (v[0] < 0 ? -1.0 : 1.0) / sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + v[3] * v[3]);
        for (int k = 0; k < 4; k++)
            q[k] = v[k] * scale;
    }
}

/* ---- the Python function ----------------------------------------------------------------------------------------- */

/* A C-contiguous float64 buffer of `ndim` dimensions (at most 3), the last of 3 items, `shape` as a reader sees it
 * ("(F, N, 3)"): get_array's, whose 0 or -1 it returns. */
static int get_points(const char *func, PyObject *obj, Py_buffer *view, const char *name, int ndim,
                      const char *shape)
{
    Py_ssize_t lengths[3] = {-1, -1, -1};
    char expected[64];
    lengths[ndim - 1] = 3;
    snprintf(expected, sizeof expected, "a C-contiguous %s array of float64", shape);
    return get_array(func, obj, view, PyBUF_C_CONTIGUOUS, name, ndim, lengths, FLOAT64, expected);
}

PyDoc_STRVAR(fit_doc,
             "fit(reference, measured, min_markers, collinear_mm) -> bytearray\n\n"
             "The least-squares rigid fit (Horn's quaternions) of the (N, 3) float64 `reference` (mm, LCS, finite)\n"
             "to each frame of the (F, N, 3) float64 `measured` (mm, GCS, NaN where unseen), both C-contiguous, in\n"
             "one pass without the interpreter lock. A frame with fewer than max(min_markers, 3) seen markers, or\n"
             "whose seen markers' RMS distance from their best-fit line is below `collinear_mm`, gets no fit.\n\n"
             "Returns 13 F float64, field after field: R (F x 9, GCS -> LCS, row-major), O (F x 3, mm) and the RMS\n"
             "residual (F, mm), with P_gcs = R.T @ P_lcs + O; NaN in a frame with no fit.");

static PyObject *fit(PyObject *module, PyObject *args, PyObject *kwargs)
{
    static char *keywords[] = {"reference", "measured", "min_markers", "collinear_mm", NULL};
    PyObject *ref_obj, *meas_obj, *result = NULL;
    Py_buffer ref, meas;
    Py_ssize_t min_markers, frames, n, i;
    double collinear_mm, *out;
    (void)module;

    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "OOnd:fit", keywords, &ref_obj, &meas_obj, &min_markers,
                                     &collinear_mm))
        return NULL;
    if (!(collinear_mm >= 0.0)) {
        PyErr_SetString(PyExc_ValueError, "fit: collinear_mm must be a number >= 0");
        return NULL;
    }
    if (get_points("fit", ref_obj, &ref, "reference", 2, "(N, 3)") < 0)
        return NULL;
    if (get_points("fit", meas_obj, &meas, "measured", 3, "(F, N, 3)") < 0)
        goto release_ref;
    n = ref.shape[0];
    frames = meas.shape[0];
    if (meas.shape[1] != n) {
        PyErr_Format(PyExc_ValueError, "fit: measured has %zd markers a frame, reference %zd", meas.shape[1], n);
        goto release;
    }
    for (i = 0; i < 3 * n; i++)
        if (!isfinite(((const double *)ref.buf)[i])) {
            PyErr_Format(PyExc_ValueError, "fit: reference marker %zd is not finite", i / 3);
            goto release;
        }
    if (frames > PY_SSIZE_T_MAX / (FIELDS * (Py_ssize_t)sizeof(double))) {
        PyErr_NoMemory();
        goto release;
    }
    result = PyByteArray_FromStringAndSize(NULL, frames * FIELDS * (Py_ssize_t)sizeof(double));
    if (result == NULL)
        goto release;
    out = (double *)PyByteArray_AS_STRING(result);

    Py_BEGIN_ALLOW_THREADS
    fit_frames((const double *)ref.buf, (const double *)meas.buf, frames, n, min_markers > 3 ? min_markers : 3,
               collinear_mm * collinear_mm, out);
    Py_END_ALLOW_THREADS

release:
    PyBuffer_Release(&meas);
release_ref:
    PyBuffer_Release(&ref);
    return result;
}

PyDoc_STRVAR(quaternions_doc,
             "quaternions(R, O) -> bytearray\n\n"
             "The unit quaternions [w, x, y, z], w >= 0, of R^T (LCS -> GCS) for the (F, 3, 3) float64 R and (F, 3)\n"
             "float64 O (mm) of F poses, both C-contiguous, by Shepperd's method: F x 4 float64, NaN where the pose\n"
             "has an entry that is not finite.");

static PyObject *quaternions(PyObject *module, PyObject *args)
{
    PyObject *R_obj, *O_obj, *result = NULL;
    Py_buffer R, O;
    (void)module;

    if (!PyArg_ParseTuple(args, "OO:quaternions", &R_obj, &O_obj))
        return NULL;
    if (get_points("quaternions", R_obj, &R, "R", 3, "(F, 3, 3)") < 0)
        return NULL;
    if (get_points("quaternions", O_obj, &O, "O", 2, "(F, 3)") < 0)
        goto release_R;
    if (R.shape[1] != 3 || O.shape[0] != R.shape[0]) {
        PyErr_Format(PyExc_ValueError, "quaternions: R must be (F, 3, 3) and O (F, 3), not (%zd, %zd, 3) and (%zd, 3)",
                     R.shape[0], R.shape[1], O.shape[0]);
        goto release;
    }
    result = PyByteArray_FromStringAndSize(NULL, R.shape[0] * 4 * (Py_ssize_t)sizeof(double));
    if (result != NULL)
        shepperd(R.buf, O.buf, R.shape[0], (double *)PyByteArray_AS_STRING(result));
release:
    PyBuffer_Release(&O);
release_R:
    PyBuffer_Release(&R);
    return result;
}

static PyMethodDef methods[] = {
    {"fit", (PyCFunction)(void (*)(void))fit, METH_VARARGS | METH_KEYWORDS, fit_doc},
    {"quaternions", quaternions, METH_VARARGS, quaternions_doc},
    {NULL, NULL, 0, NULL},
};

MOCAPD_MODULE(_rigidfit, "The batched least-squares rigid fit (daemon/stages/model/rigid.py).")
