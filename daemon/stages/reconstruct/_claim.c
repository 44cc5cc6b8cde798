/* _claim: the correspondence stage's first pass, the tracker's predictions claiming centroids (see
 * daemon/stages/reconstruct/correspond.py, pass 1).
 *
 * claim(uv, free, X, P, lo, hi, focal, gate, radius) -> bytes
 *
 * Each of K predicted points X (K, 3) mm is projected by every camera's P (C, 3, 4) (rows p1, p2, p3: u = p1·X̃ / w,
 * v = p2·X̃ / w, w = p3·X̃, the depth in mm for mocapd's scaled matrices). A projection is usable when w > 0 and it
 * lies within lo ≤ u ≤ hi[c, 0], lo ≤ v ≤ hi[c, 1] (px: the image less its border). In camera c, a usable projection
 * claims the free centroid (free[c, j] nonzero) of uv (C, m, 2) px nearest to it, when it is also the usable
 * projection nearest to that centroid (both nearest by squared distance, the first index on a tie) and lies within
 * the claim's radius: focal[c] · gate[k] / w px (the prediction's uncertainty gate[k] mm seen at its depth), or
 * `radius` px for every claim when gate is None. A NaN gate claims nothing.
 *
 * The result is K × C int64, row k the centroid index prediction k claimed in each camera, −1 where none: the same
 * claims as the numpy formulation in the module's history (distances from the projections to the free centroids,
 * argmin both ways), in one pass without the interpreter lock and without its (C, K, m) temporaries. Arguments must
 * be C-contiguous float64 arrays (free: bool); the caller (correspond.py) builds them, and this module
 * checks their shapes.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>

#include "../../core/_arrays.h"
#include "../../core/_module.h"

/* The claims (module comment) into rays (K × C, −1 where none). Scratch, per camera: each projection's u, v and w
 * (NaN where it is not usable) and its nearest free centroid's squared distance and index (K each), and each free
 * centroid's nearest usable projection's (m each). Needs no interpreter lock. */
static void claim_all(const double *uv, const uint8_t *free, const double *X, const double *P, double lo,
                      const double *hi, const double *focal, const double *gate, double radius, Py_ssize_t C,
                      Py_ssize_t m, Py_ssize_t K, int64_t *rays, double *pu, double *pv, double *pw, double *row_d,
                      Py_ssize_t *row_j, double *col_d, Py_ssize_t *col_k)
{
    for (Py_ssize_t i = 0; i < K * C; i++)
        rays[i] = -1;
    for (Py_ssize_t c = 0; c < C; c++) {
        const double *p = P + 12 * c;
        const double *obs = uv + 2 * m * c;
        const uint8_t *open = free + m * c;
        for (Py_ssize_t k = 0; k < K; k++) {
            const double x = X[3 * k], y = X[3 * k + 1], z = X[3 * k + 2];
            const double w = p[8] * x + p[9] * y + p[10] * z + p[11];
            const double u = (p[0] * x + p[1] * y + p[2] * z + p[3]) / w;
            const double v = (p[4] * x + p[5] * y + p[6] * z + p[7]) / w;
            const int usable = w > 0 && u >= lo && v >= lo && u <= hi[2 * c] && v <= hi[2 * c + 1];
            pu[k] = u, pv[k] = v, pw[k] = usable ? w : NAN;
            row_d[k] = INFINITY, row_j[k] = -1;
        }
        for (Py_ssize_t j = 0; j < m; j++)
            col_d[j] = INFINITY, col_k[j] = -1;
        for (Py_ssize_t k = 0; k < K; k++) {
            if (!(pw[k] > 0))
                continue;
            for (Py_ssize_t j = 0; j < m; j++) {
                if (!open[j])
                    continue;
                double du = pu[k] - obs[2 * j], dv = pv[k] - obs[2 * j + 1];
                du *= du;
                dv *= dv;
                du += dv;
                if (du < row_d[k])
                    row_d[k] = du, row_j[k] = j;
                if (du < col_d[j])
                    col_d[j] = du, col_k[j] = k;
            }
        }
        for (Py_ssize_t k = 0; k < K; k++) {
            const Py_ssize_t j = row_j[k];
            if (j < 0 || col_k[j] != k)
                continue;
            const double r = gate ? focal[c] * gate[k] / pw[k] : radius;
            if (row_d[k] <= r * r)
                rays[C * k + c] = j;
        }
    }
}

PyDoc_STRVAR(claim_doc,
             "claim(uv, free, X, P, lo, hi, focal, gate, radius) -> bytes\n\n"
             "The centroids of uv (C, m, 2) px where free (C, m) that the predictions X (K, 3) mm claim in each camera\n"
             "of P (C, 3, 4): the nearest free centroid to a usable projection (w > 0, within lo..hi (C, 2) px) that\n"
             "has that projection as its nearest, within focal (C,) * gate (K,) / w px, or radius px when gate is\n"
             "None. K x C int64, -1 where a prediction claims nothing in a camera.");

static PyObject *claim(PyObject *module, PyObject *args)
{
    enum { UV, FREE, X, P, HI, FOCAL, GATE, ARRAYS };
    static const char *names[ARRAYS] = {"uv", "free", "X", "P", "hi", "focal", "gate"};
    static const int ndims[ARRAYS] = {3, 2, 2, 3, 2, 1, 1};
    static const char *expected[ARRAYS] = {"a 3-D C-contiguous array of float64", "a 2-D C-contiguous array of bool",
                                           "a 2-D C-contiguous array of float64", "a 3-D C-contiguous array of float64",
                                           "a 2-D C-contiguous array of float64", "a 1-D C-contiguous array of float64",
                                           "a 1-D C-contiguous array of float64"};
    const Py_ssize_t any[3] = {-1, -1, -1};
    PyObject *obj[ARRAYS], *result = NULL;
    Py_buffer a[ARRAYS];
    int held = 0;
    double lo, radius;
    (void)module;

    if (!PyArg_ParseTuple(args, "OOOOdOOOd:claim", &obj[UV], &obj[FREE], &obj[X], &obj[P], &lo, &obj[HI],
                          &obj[FOCAL], &obj[GATE], &radius))
        return NULL;
    const int given = obj[GATE] == Py_None ? GATE : ARRAYS; /* the arrays passed: gate may be None */
    for (; held < given; held++)
        if (get_array("claim", obj[held], &a[held], PyBUF_C_CONTIGUOUS, names[held], ndims[held], any,
                      held == FREE ? BOOL : FLOAT64, expected[held]) < 0)
            goto done;
    const Py_ssize_t C = a[UV].shape[0], m = a[UV].shape[1], K = a[X].shape[0];
    if (a[UV].shape[2] != 2 || a[FREE].shape[0] != C || a[FREE].shape[1] != m || a[X].shape[1] != 3 ||
        a[P].shape[0] != C || a[P].shape[1] != 3 || a[P].shape[2] != 4 || a[HI].shape[0] != C ||
        a[HI].shape[1] != 2 || a[FOCAL].shape[0] != C || (given == ARRAYS && a[GATE].shape[0] != K)) {
        PyErr_Format(PyExc_ValueError,
                     "claim: shapes disagree: uv (C, m, 2), free (C, m), X (K, 3), P (C, 3, 4), hi (C, 2), focal (C,) "
                     "and gate (K,) for C = %zd cameras, m = %zd centroids, K = %zd predictions", C, m, K);
        goto done;
    }
    double *scratch = PyMem_RawMalloc((size_t)(4 * K + m + 1) * sizeof(double));
    Py_ssize_t *index = PyMem_RawMalloc((size_t)(K + m + 1) * sizeof(Py_ssize_t));
    result = PyBytes_FromStringAndSize(NULL, K * C * (Py_ssize_t)sizeof(int64_t));
    if (scratch == NULL || index == NULL || result == NULL) {
        Py_CLEAR(result);
        PyErr_NoMemory();
    } else {
        int64_t *rays = (int64_t *)PyBytes_AS_STRING(result);
        Py_BEGIN_ALLOW_THREADS
        claim_all(a[UV].buf, a[FREE].buf, a[X].buf, a[P].buf, lo, a[HI].buf, a[FOCAL].buf,
                  given == ARRAYS ? a[GATE].buf : NULL, radius, C, m, K, rays, scratch, scratch + K, scratch + 2 * K,
                  scratch + 3 * K, index, scratch + 4 * K, index + K);
        Py_END_ALLOW_THREADS
    }
    PyMem_RawFree(scratch);
    PyMem_RawFree(index);
done:
    release(a, held);
    return result;
}

static PyMethodDef methods[] = {
    {"claim", claim, METH_VARARGS, claim_doc},
    {NULL, NULL, 0, NULL},
};

MOCAPD_MODULE(_claim, "The tracker's predictions claiming centroids, in one pass (correspond.py).")
