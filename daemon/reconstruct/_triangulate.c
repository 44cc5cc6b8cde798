/* _triangulate: the per-point work of the batched triangulation (see daemon/reconstruct/triangulate.py).
 *
 * solve(points2d, cameras, out, counts, homogeneous, max_iterations, tol, start=None) -> int
 *
 * N points seen by C cameras. `points2d` (C, N, 2) float64, any strides: the ideal image points u, v (px), NaN where
 * a camera does not see a point. `cameras` (C, CAMERA_FIELDS) float64, C-contiguous, a row per camera: its matrix P
 * (3 × 4, row after row, rows p1, p2, p3), then 1/fx, 1/fy, the skew s, cx, cy of its intrinsics K, and 1/|p3'|
 * (p3' the first three entries of p3, so that the homogeneous coordinate w of P X̃ over |p3'| is the depth). Each
 * point is worked on from the cameras that see it, its unseen views skipped, with the interpreter lock released:
 *
 * 1. Its start. The normal matrix B = AᵀA (4 × 4) of the linear DLT equations (u p3 − p1)·X̃ = 0 and
 *    (v p3 − p2)·X̃ = 0, X̃ = (X, 1), accumulated camera by camera; with B = [[M, m], [mᵀ, β]], the inhomogeneous
 *    least-squares solution X₀ = −M⁻¹ m. With `homogeneous`, the homogeneous solution instead (the unit X̃ minimising
 *    |A X̃|): X = −(M − λI)⁻¹ m with λ, B's smallest eigenvalue, the root of the secular equation β − λ + m·X(λ) = 0,
 *    from two Newton steps from λ = 0, the second applied to first order (dX/dλ = (M − λI)⁻¹ X). That solution is
 *    trusted when M − λI stayed positive definite (its leading minors are > 0), the last step moved X by at most
 *    NEWTON_TOL relative, and X is finite. With `start` ((N, 3) float64, any strides), its rows are the starts. A
 *    point seen by fewer than two cameras, or whose start is not finite or (homogeneous) not trusted, is NaN.
 * 2. `max_iterations` Gauss–Newton steps δ on its reprojection error Σ |π(P X) − (u, v)|² (maximum likelihood under
 *    Gaussian pixel noise): JᵀJ δ = −Jᵀr, J the derivative (2 × 3 per camera) of the projections and r their
 *    residuals, with the diagonal of JᵀJ times 1 + d, d the point's damping (Levenberg–Marquardt; 0 at first). A
 *    step that does not increase the cost is taken and d becomes 0.1 d; one that does is undone and d becomes
 *    max(10 d, 1e-3). The points step together, iteration after iteration, and stop after the first iteration in
 *    which no coordinate of any point's step exceeds `tol` (world units; a NaN step exceeds it).
 * 3. Its residuals at the final X: the RMS over the cameras of the reprojection error (px), and the mean distance
 *    (world units) from X to the cameras' rays through the observations, z |e × d| / |d| with d = K⁻¹ (u, v, 1),
 *    e = K⁻¹ (du, dv, 0) for the reprojection residual (du, dv) and z the depth of X.
 *
 * All 3 × 3 systems are symmetric and solved by cofactors. `out` (OUT_FIELDS, N) float64, C-contiguous and writable,
 * receives the rows X, Y, Z (world units), the RMS reprojection error (px) and the mean ray distance (world units),
 * NaN for a point left NaN; `counts` (N,) int64, C-contiguous and writable, the number of cameras that saw each
 * point. Returns how many points seen by two or more cameras have an untrusted homogeneous solution (left NaN): the
 * caller solves them otherwise (an SVD) and passes its solutions as `start`.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#define CAMERA_FIELDS 18 /* P (12), then 1/fx, 1/fy, skew, cx, cy, 1/|p3'| */
#define INTRINSICS 12    /* where 1/fx is in a camera's row */
#define OUT_FIELDS 5     /* X, Y, Z, RMS reprojection error, mean ray distance */
#define NEWTON_TOL 1e-7  /* the homogeneous solution's last step, relative, when it is trusted */

typedef struct {
    const double *camera; /* n_cameras rows of CAMERA_FIELDS */
    Py_ssize_t n_cameras;
    const char *uv; /* points2d's items, and its strides (bytes) */
    Py_ssize_t camera_stride, point_stride, coordinate_stride;
} Views;

/* Camera c's observation u, v of point n; whether it sees it (both finite). */
static inline int observed(const Views *views, Py_ssize_t c, Py_ssize_t n, double *u, double *v)
{
    const char *at = views->uv + c * views->camera_stride + n * views->point_stride;
    memcpy(u, at, sizeof *u);
    memcpy(v, at + views->coordinate_stride, sizeof *v);
    return isfinite(*u) && isfinite(*v);
}

static inline double dot3(const double a[3], const double b[3])
{
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

/* The cofactors `cof` of the symmetric 3 × 3 matrix `a`, both stored as 00 11 22 01 02 12; returns its determinant. */
static double cofactors(const double a[6], double cof[6])
{
    cof[0] = a[1] * a[2] - a[5] * a[5];
    cof[1] = a[0] * a[2] - a[4] * a[4];
    cof[2] = a[0] * a[1] - a[3] * a[3];
    cof[3] = a[4] * a[5] - a[3] * a[2];
    cof[4] = a[3] * a[5] - a[4] * a[1];
    cof[5] = a[3] * a[4] - a[0] * a[5];
    return a[0] * cof[0] + a[3] * cof[3] + a[4] * cof[4];
}

/* S += a aᵀ + b bᵀ for the symmetric 3 × 3 S (stored as for cofactors) and the first 3 entries of a and b. */
static inline void add_outer(double S[6], const double *a, const double *b)
{
    S[0] += a[0] * a[0] + b[0] * b[0];
    S[1] += a[1] * a[1] + b[1] * b[1];
    S[2] += a[2] * a[2] + b[2] * b[2];
    S[3] += a[0] * a[1] + b[0] * b[1];
    S[4] += a[0] * a[2] + b[0] * b[2];
    S[5] += a[1] * a[2] + b[1] * b[2];
}

/* x = a⁻¹ r from a's cofactors and determinant (inf or NaN when a is singular). */
static void solve3(const double cof[6], double det, const double r[3], double x[3])
{
    x[0] = (cof[0] * r[0] + cof[3] * r[1] + cof[4] * r[2]) / det;
    x[1] = (cof[3] * r[0] + cof[1] * r[1] + cof[5] * r[2]) / det;
    x[2] = (cof[4] * r[0] + cof[5] * r[1] + cof[2] * r[2]) / det;
}

/* Point n's linear DLT solution X (step 1 of the header): the homogeneous one with `homogeneous`, else the
 * inhomogeneous one. Returns 1 when it is finite and (homogeneous) trusted, else 0. */
static int linear(const Views *views, Py_ssize_t n, int homogeneous, double X[3])
{
    double M[6] = {0}, minus_m[3] = {0}, beta = 0, cof[6], det, u, v;

    for (Py_ssize_t c = 0; c < views->n_cameras; c++) {
        const double *p = views->camera + c * CAMERA_FIELDS;
        double a[4], b[4];
        if (!observed(views, c, n, &u, &v))
            continue;
        for (int i = 0; i < 4; i++) {
            a[i] = u * p[8 + i] - p[i];
            b[i] = v * p[8 + i] - p[4 + i];
        }
        add_outer(M, a, b);
        for (int i = 0; i < 3; i++)
            minus_m[i] -= a[i] * a[3] + b[i] * b[3];
        beta += a[3] * a[3] + b[3] * b[3];
    }
    det = cofactors(M, cof);
    solve3(cof, det, minus_m, X);
    if (homogeneous) {
        const double lambda = (beta - dot3(minus_m, X)) / (1.0 + dot3(X, X));
        double step, correction[3];
        for (int i = 0; i < 3; i++)
            M[i] -= lambda;
        det = cofactors(M, cof);
        solve3(cof, det, minus_m, X);
        step = (beta - lambda - dot3(minus_m, X)) / (1.0 + dot3(X, X));
        solve3(cof, det, X, correction);
        for (int i = 0; i < 3; i++) {
            correction[i] *= step;
            X[i] += correction[i];
        }
        if (!(M[0] > 0 && cof[2] > 0 && det > 0 &&
              dot3(correction, correction) <= NEWTON_TOL * NEWTON_TOL * dot3(X, X)))
            return 0;
    }
    return isfinite(X[0]) && isfinite(X[1]) && isfinite(X[2]);
}

/* The cost Σ du² + dv² of point n at X over the cameras that see it, (du, dv) the reprojection residuals (px). When
 * H is not NULL, also the Gauss–Newton normal equations there: JᵀJ into H (stored as for cofactors) and Jᵀr into g;
 * when ray is not NULL, the sum over those cameras of X's distance to the ray through the observation. */
static double evaluate(const Views *views, Py_ssize_t n, const double X[3], double H[6], double g[3], double *ray)
{
    double cost = 0.0, u, v;

    if (H != NULL) {
        memset(H, 0, 6 * sizeof *H);
        memset(g, 0, 3 * sizeof *g);
    }
    if (ray != NULL)
        *ray = 0.0;
    for (Py_ssize_t c = 0; c < views->n_cameras; c++) {
        const double *p = views->camera + c * CAMERA_FIELDS;
        double iw, uh, vh, du, dv;
        if (!observed(views, c, n, &u, &v))
            continue;
        iw = 1.0 / (p[8] * X[0] + p[9] * X[1] + p[10] * X[2] + p[11]);
        uh = (p[0] * X[0] + p[1] * X[1] + p[2] * X[2] + p[3]) * iw;
        vh = (p[4] * X[0] + p[5] * X[1] + p[6] * X[2] + p[7]) * iw;
        du = uh - u;
        dv = vh - v;
        cost += du * du + dv * dv;
        if (H != NULL) {
            double ju[3], jv[3]; /* the derivatives of uh and vh by X */
            for (int i = 0; i < 3; i++) {
                ju[i] = (p[i] - uh * p[8 + i]) * iw;
                jv[i] = (p[4 + i] - vh * p[8 + i]) * iw;
                g[i] += ju[i] * du + jv[i] * dv;
            }
            add_outer(H, ju, jv);
        }
        if (ray != NULL) {
            /* In normalised coordinates the ray is d = (x, y, 1) and X is z (d + e), e = (ex, ey, 0). */
            const double *k = p + INTRINSICS; /* 1/fx, 1/fy, skew, cx, cy, 1/|p3'| */
            const double ey = dv * k[1], y = (v - k[4]) * k[1];
            const double ex = (du - k[2] * ey) * k[0], x = (u - k[3] - k[2] * y) * k[0];
            const double cross = ex * y - ey * x;
            *ray += sqrt((cross * cross + ex * ex + ey * ey) / (x * x + y * y + 1.0)) * k[5] / fabs(iw);
        }
    }
    return cost;
}

/* Steps 1-3 of the header for all N points; `start` NULL for the linear solution, `damping` N zeros (NULL when
 * max_iterations is 0). Returns the number of untrusted homogeneous solutions. */
static Py_ssize_t solve_points(const Views *views, Py_ssize_t N, int homogeneous, const Py_buffer *start,
                               int max_iterations, double tol, double *out, int64_t *counts, double *damping)
{
    double *x = out, *y = out + N, *z = out + 2 * N, *rms = out + 3 * N, *ray = out + 4 * N;
    Py_ssize_t untrusted = 0;

    for (Py_ssize_t n = 0; n < N; n++) {
        double X[3], u, v;
        int64_t seen = 0;
        int usable = 0;
        for (Py_ssize_t c = 0; c < views->n_cameras; c++)
            seen += observed(views, c, n, &u, &v);
        counts[n] = seen;
        if (seen >= 2 && start != NULL) {
            for (int i = 0; i < 3; i++)
                memcpy(&X[i], (const char *)start->buf + n * start->strides[0] + i * start->strides[1], sizeof X[i]);
            usable = isfinite(X[0]) && isfinite(X[1]) && isfinite(X[2]);
        } else if (seen >= 2) {
            usable = linear(views, n, homogeneous, X);
            untrusted += homogeneous && !usable;
        }
        x[n] = usable ? X[0] : NAN;
        y[n] = usable ? X[1] : NAN;
        z[n] = usable ? X[2] : NAN;
    }

    for (int iteration = 0; iteration < max_iterations; iteration++) {
        int small = 1; /* no step has a coordinate above tol */
        for (Py_ssize_t n = 0; n < N; n++) {
            double X[3] = {x[n], y[n], z[n]}, H[6], g[3], cof[6], det, step[3], candidate[3], cost;
            if (isnan(X[0]))
                continue;
            cost = evaluate(views, n, X, H, g, NULL);
            for (int i = 0; i < 3; i++) {
                H[i] *= 1.0 + damping[n];
                g[i] = -g[i];
            }
            det = cofactors(H, cof);
            solve3(cof, det, g, step);
            for (int i = 0; i < 3; i++) {
                small &= fabs(step[i]) <= tol;
                candidate[i] = X[i] + step[i];
            }
            if (evaluate(views, n, candidate, NULL, NULL, NULL) <= cost) {
                x[n] = candidate[0];
                y[n] = candidate[1];
                z[n] = candidate[2];
                damping[n] *= 0.1;
            } else {
                damping[n] = fmax(10.0 * damping[n], 1e-3);
            }
        }
        if (small)
            break;
    }

    for (Py_ssize_t n = 0; n < N; n++) {
        const double X[3] = {x[n], y[n], z[n]};
        double distances, cost;
        if (isnan(X[0])) {
            rms[n] = ray[n] = NAN;
            continue;
        }
        cost = evaluate(views, n, X, NULL, NULL, &distances);
        rms[n] = sqrt(cost / (double)counts[n]);
        ray[n] = distances / (double)counts[n];
    }
    return untrusted;
}

/* Whether a buffer's items are float64 (`integer` 0) or int64 (`integer` 1), in native order. */
static int has_format(const Py_buffer *view, int integer)
{
    const char *f = view->format != NULL ? view->format : "B";
    if (*f == '@' || *f == '=')
        f++;
    if (!integer)
        return strcmp(f, "d") == 0;
    return view->itemsize == 8 && (strcmp(f, "q") == 0 || strcmp(f, "l") == 0);
}

/* A view of `obj` (with `flags`) of `ndim` dimensions, `shape` (-1: any length), and float64 items (int64 with
 * `integer`); `expected` describes that to a reader. 0, or -1 with an exception set (and no view held). */
static int get_array(PyObject *obj, Py_buffer *view, int flags, const char *name, int ndim, const Py_ssize_t *shape,
                     int integer, const char *expected)
{
    char got[96];
    int length, matches = 1;
    if (PyObject_GetBuffer(obj, view, flags | PyBUF_FORMAT) < 0)
        return -1;
    if (view->ndim != ndim || !has_format(view, integer)) {
        PyErr_Format(PyExc_TypeError, "solve: %s must be %s, not %d-D of format '%s'", name, expected, view->ndim,
                     view->format != NULL ? view->format : "B");
        PyBuffer_Release(view);
        return -1;
    }
    for (int i = 0; i < ndim; i++)
        matches &= shape[i] < 0 || view->shape[i] == shape[i];
    if (matches)
        return 0;
    length = snprintf(got, sizeof got, "(");
    for (int i = 0; i < ndim && length > 0 && length < (int)sizeof got; i++)
        length += snprintf(got + length, sizeof got - (size_t)length, i ? ", %zd" : "%zd", view->shape[i]);
    PyErr_Format(PyExc_ValueError, "solve: %s must be %s, not of shape %s)", name, expected, got);
    PyBuffer_Release(view);
    return -1;
}

PyDoc_STRVAR(solve_doc,
             "solve(points2d, cameras, out, counts, homogeneous, max_iterations, tol, start=None) -> int\n\n"
             "Triangulate N points seen by C cameras without the interpreter lock: `points2d` (C, N, 2) float64 the\n"
             "ideal image points (px; NaN where unseen, any strides); `cameras` (C, 18) float64, a row per camera:\n"
             "P (3 x 4, row by row), 1/fx, 1/fy, skew, cx, cy of K, 1/|p3'|. Each point starts from its linear DLT\n"
             "solution (inhomogeneous; the homogeneous one when `homogeneous`, or the row of `start` (N, 3) float64),\n"
             "takes up to `max_iterations` damped Gauss-Newton steps on its reprojection error, all points together\n"
             "until no coordinate of any step exceeds `tol` (world units), and gets its residuals.\n\n"
             "Fills `out` (5, N) float64 with X, Y, Z, the RMS reprojection error (px) and the mean distance to the\n"
             "rays, NaN for a point seen by fewer than two cameras or whose start is not finite or not trusted, and\n"
             "`counts` (N,) int64 with the cameras that saw each (both C-contiguous). Returns the number of points\n"
             "seen by two or more cameras whose homogeneous solution was not trusted (left NaN).");

static PyObject *solve(PyObject *module, PyObject *args, PyObject *kwargs)
{
    static char *keywords[] = {"points2d", "cameras", "out", "counts", "homogeneous", "max_iterations", "tol",
                               "start", NULL};
    PyObject *points_obj, *cameras_obj, *out_obj, *counts_obj, *start_obj = Py_None, *result = NULL;
    Py_buffer points, cameras, out, counts, start;
    int homogeneous, max_iterations, views_held = 0, failed = 0;
    double tol, *damping = NULL;
    Py_ssize_t n_cameras, n, untrusted = 0;
    Views views;
    (void)module;

    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "OOOOpid|O:solve", keywords, &points_obj, &cameras_obj, &out_obj,
                                     &counts_obj, &homogeneous, &max_iterations, &tol, &start_obj))
        return NULL;
    if (max_iterations < 0) {
        PyErr_Format(PyExc_ValueError, "solve: max_iterations must be >= 0, not %d", max_iterations);
        return NULL;
    }
    if (!(tol >= 0)) {
        PyErr_SetString(PyExc_ValueError, "solve: tol must be a number >= 0");
        return NULL;
    }
    if (homogeneous && start_obj != Py_None) {
        PyErr_SetString(PyExc_ValueError, "solve: a start is given, so homogeneous must be false");
        return NULL;
    }
    {
        const Py_ssize_t any[3] = {-1, -1, 2};
        if (get_array(points_obj, &points, PyBUF_STRIDES, "points2d", 3, any, 0, "a (C, N, 2) array of float64") < 0)
            return NULL;
    }
    views_held++;
    n_cameras = points.shape[0];
    n = points.shape[1];
    {
        const Py_ssize_t shape[2] = {n_cameras, CAMERA_FIELDS};
        if (get_array(cameras_obj, &cameras, PyBUF_C_CONTIGUOUS, "cameras", 2, shape, 0,
                      "a C-contiguous (C, 18) array of float64, C the cameras of points2d") < 0)
            goto done;
    }
    views_held++;
    {
        const Py_ssize_t shape[2] = {OUT_FIELDS, n};
        if (get_array(out_obj, &out, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE, "out", 2, shape, 0,
                      "a writable C-contiguous (5, N) array of float64, N the points of points2d") < 0)
            goto done;
    }
    views_held++;
    if (get_array(counts_obj, &counts, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE, "counts", 1, &n, 1,
                  "a writable C-contiguous (N,) array of int64, N the points of points2d") < 0)
        goto done;
    views_held++;
    if (start_obj != Py_None) {
        const Py_ssize_t shape[2] = {n, 3};
        if (get_array(start_obj, &start, PyBUF_STRIDES, "start", 2, shape, 0,
                      "None or an (N, 3) array of float64, N the points of points2d") < 0)
            goto done;
        views_held++;
    }
    views.camera = cameras.buf;
    views.n_cameras = n_cameras;
    views.uv = points.buf;
    views.camera_stride = points.strides[0];
    views.point_stride = points.strides[1];
    views.coordinate_stride = points.strides[2];

    Py_BEGIN_ALLOW_THREADS
    if (max_iterations > 0 && n > 0) {
        damping = PyMem_RawCalloc((size_t)n, sizeof *damping);
        failed = damping == NULL;
    }
    if (!failed)
        untrusted = solve_points(&views, n, homogeneous, views_held > 4 ? &start : NULL, max_iterations, tol, out.buf,
                                 counts.buf, damping);
    PyMem_RawFree(damping);
    Py_END_ALLOW_THREADS

    result = failed ? PyErr_NoMemory() : PyLong_FromSsize_t(untrusted);
done:
    if (views_held > 4)
        PyBuffer_Release(&start);
    if (views_held > 3)
        PyBuffer_Release(&counts);
    if (views_held > 2)
        PyBuffer_Release(&out);
    if (views_held > 1)
        PyBuffer_Release(&cameras);
    PyBuffer_Release(&points);
    return result;
}

static PyMethodDef methods[] = {
    {"solve", (PyCFunction)(void (*)(void))solve, METH_VARARGS | METH_KEYWORDS, solve_doc},
    {NULL, NULL, 0, NULL},
};

static PyModuleDef_Slot slots[] = {
#ifdef Py_GIL_DISABLED
    {Py_mod_gil, Py_MOD_GIL_NOT_USED}, /* no state of its own */
#endif
    {0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "_triangulate",
    "The triangulation's per-point work: start, refinement and residuals (daemon/reconstruct/triangulate.py).",
    0, methods, slots, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__triangulate(void)
{
    return PyModuleDef_Init(&module_def);
}
