/* _triangulate: the per-point work of the batched triangulation (see daemon/stages/reconstruct/triangulate.py).
 *
 * solve(points2d, cameras, out, counts, homogeneous, max_iterations, tol, start=None) -> int
 * drop(points2d, cameras, out, counts, dropped, homogeneous, max_iterations, tol, limit, points=None) -> list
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
 *
 * drop takes solve's arguments and results (`out`, `counts`, in and out), and:
 *
 * 4. Outlier rays, point by point. While the largest reprojection error hypot(du, dv) of a point's rays (at the X of
 *    step 3; the first camera of equal ones) exceeds `limit` px, and at most C − 2 times, that ray is dropped and the
 *    point solved again, steps 1-3, from its remaining rays (alone: its refinement stops on its own steps). A point
 *    left with fewer than two rays is NaN. `dropped` (N, C) bool, C-contiguous and writable: the rays dropped, in
 *    and out; those marked on entry are taken as unseen and count against the C − 2. Looked at are the points whose
 *    residuals allow such a ray, RMS × √count > limit (as max |r| ≤ √(Σ |r|²)), or, when `points` ((K,) int64
 *    indices) is given, every one of those, from the X, Y, Z in `out` (their residuals are computed there; a
 *    non-finite X leaves the point NaN). Returns the indices of the points left NaN because a solution from fewer
 *    rays was an untrusted homogeneous one: the caller solves them otherwise and passes them as `points`.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

#include "../../core/_arrays.h"
#include "../../core/_module.h"

#define CAMERA_FIELDS 18 /* P (12), then 1/fx, 1/fy, skew, cx, cy, 1/|p3'| */
#define INTRINSICS 12    /* where 1/fx is in a camera's row */
#define OUT_FIELDS 5     /* X, Y, Z, RMS reprojection error, mean ray distance */
#define NEWTON_TOL 1e-7  /* the homogeneous solution's last step, relative, when it is trusted */

typedef struct {
    const double *camera; /* n_cameras rows of CAMERA_FIELDS */
    Py_ssize_t n_cameras;
    const char *uv; /* points2d's items, and its strides (bytes) */
    Py_ssize_t camera_stride, point_stride, coordinate_stride;
    const unsigned char *dropped; /* (N, n_cameras): the rays dropped as outliers, taken as unseen; or NULL */
} Views;

/* The rays of a point at X, from evaluate: how many cameras see it, and the one whose reprojection error is the
 * largest (the first of equals; -1 if none is a number) with that error (px; -1 then). */
typedef struct {
    int64_t seen;
    Py_ssize_t worst;
    double worst_px;
} Rays;

/* Camera c's observation u, v of point n; whether it sees it (both finite, and the ray not dropped). */
static inline int observed(const Views *views, Py_ssize_t c, Py_ssize_t n, double *u, double *v)
{
    const char *at = views->uv + c * views->camera_stride + n * views->point_stride;
    if (views->dropped != NULL && views->dropped[n * views->n_cameras + c])
        return 0;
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
 * when ray is not NULL, the sum over those cameras of X's distance to the ray through the observation; when rays is
 * not NULL, those cameras' count and the worst of them (hypot(du, dv) the error). */
static double evaluate(const Views *views, Py_ssize_t n, const double X[3], double H[6], double g[3], double *ray,
                       Rays *rays)
{
    double cost = 0.0, u, v;

    if (H != NULL) {
        memset(H, 0, 6 * sizeof *H);
        memset(g, 0, 3 * sizeof *g);
    }
    if (ray != NULL)
        *ray = 0.0;
    if (rays != NULL)
        *rays = (Rays){0, -1, -1.0};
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
        if (rays != NULL) {
            const double error = hypot(du, dv);
            rays->seen++;
            if (error > rays->worst_px) {
                rays->worst = c;
                rays->worst_px = error;
            }
        }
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
 * max_iterations is 0), `rays` NULL or N Rays for the points' final rays (left as they are for a NaN point). Returns
 * the number of untrusted homogeneous solutions. */
static Py_ssize_t solve_points(const Views *views, Py_ssize_t N, int homogeneous, const Py_buffer *start,
                               int max_iterations, double tol, double *out, int64_t *counts, double *damping,
                               Rays *rays)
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
            cost = evaluate(views, n, X, H, g, NULL, NULL);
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
            if (evaluate(views, n, candidate, NULL, NULL, NULL, NULL) <= cost) {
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
        cost = evaluate(views, n, X, NULL, NULL, &distances, rays != NULL ? rays + n : NULL);
        rms[n] = sqrt(cost / (double)counts[n]);
        ray[n] = distances / (double)counts[n];
    }
    return untrusted;
}

/* Step 4 of the header for point n of N, solved in `out` and `counts` from its rays not `dropped` ((N, C), in and
 * out). Returns 1 when a solution from fewer rays was an untrusted homogeneous one (the point is left NaN), else 0. */
static int drop_point(const Views *views, Py_ssize_t N, Py_ssize_t n, int homogeneous, int max_iterations, double tol,
                      double limit, double *out, int64_t *counts, unsigned char *dropped)
{
    const Py_ssize_t C = views->n_cameras;
    double X[3] = {out[n], out[N + n], out[2 * N + n]}, distances, cost;
    Views one = *views; /* point n alone */
    unsigned char *mine = dropped + n * C;
    Py_ssize_t drops = 0;
    Rays rays;

    for (Py_ssize_t c = 0; c < C; c++)
        drops += mine[c] != 0;
    if (!(isfinite(X[0]) && isfinite(X[1]) && isfinite(X[2]))) {
        for (int k = 0; k < OUT_FIELDS; k++)
            out[k * N + n] = NAN;
        return 0;
    }
    cost = evaluate(views, n, X, NULL, NULL, &distances, &rays);
    counts[n] = rays.seen;
    out[3 * N + n] = sqrt(cost / (double)rays.seen);
    out[4 * N + n] = distances / (double)rays.seen;
    one.uv += n * views->point_stride;
    one.dropped = mine;
    for (; drops < C - 2 && rays.worst_px > limit; drops++) {
        double solved[OUT_FIELDS], damping = 0.0;
        Py_ssize_t untrusted;
        mine[rays.worst] = 1;
        untrusted = solve_points(&one, 1, homogeneous, NULL, max_iterations, tol, solved, &counts[n], &damping, &rays);
        for (int k = 0; k < OUT_FIELDS; k++)
            out[k * N + n] = solved[k];
        if (isnan(solved[0]))
            return untrusted > 0;
    }
    return 0;
}

enum { POINTS, CAMERAS, OUT, COUNTS, COMMON }; /* the buffers that solve and drop both take, then their own */

/* Whether max_iterations and tol are valid; else an exception is set. */
static int check_steps(const char *function, int max_iterations, double tol)
{
    if (max_iterations < 0) {
        PyErr_Format(PyExc_ValueError, "%s: max_iterations must be >= 0, not %d", function, max_iterations);
        return 0;
    }
    if (!(tol >= 0)) {
        PyErr_Format(PyExc_ValueError, "%s: tol must be a number >= 0", function);
        return 0;
    }
    return 1;
}

/* The COMMON buffers of `function` (points2d, cameras, out, counts) checked into `view`, and `views` on them,
 * after its max_iterations and tol, and `invalid`: NULL, or what else is wrong with its arguments (a ValueError).
 * 0, or -1 with an exception set (and none held). */
static int get_common(const char *function, PyObject *const obj[COMMON], Py_buffer view[COMMON], Views *views,
                      int max_iterations, double tol, const char *invalid)
{
    const Py_ssize_t any[3] = {-1, -1, 2};
    Py_ssize_t n;
    if (!check_steps(function, max_iterations, tol))
        return -1;
    if (invalid != NULL) {
        PyErr_Format(PyExc_ValueError, "%s: %s", function, invalid);
        return -1;
    }
    if (get_array(function, obj[POINTS], &view[POINTS], PyBUF_STRIDES, "points2d", 3, any, FLOAT64,
                  "a (C, N, 2) array of float64") < 0)
        return -1;
    n = view[POINTS].shape[1];
    {
        const Py_ssize_t shape[2] = {view[POINTS].shape[0], CAMERA_FIELDS};
        if (get_array(function, obj[CAMERAS], &view[CAMERAS], PyBUF_C_CONTIGUOUS, "cameras", 2, shape, FLOAT64,
                      "a C-contiguous (C, 18) array of float64, C the cameras of points2d") < 0)
            goto fail_points;
    }
    {
        const Py_ssize_t shape[2] = {OUT_FIELDS, n};
        if (get_array(function, obj[OUT], &view[OUT], PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE, "out", 2, shape, FLOAT64,
                      "a writable C-contiguous (5, N) array of float64, N the points of points2d") < 0)
            goto fail_cameras;
    }
    if (get_array(function, obj[COUNTS], &view[COUNTS], PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE, "counts", 1, &n, INT64,
                  "a writable C-contiguous (N,) array of int64, N the points of points2d") < 0)
        goto fail_out;
    views->camera = view[CAMERAS].buf;
    views->n_cameras = view[POINTS].shape[0];
    views->uv = view[POINTS].buf;
    views->camera_stride = view[POINTS].strides[0];
    views->point_stride = view[POINTS].strides[1];
    views->coordinate_stride = view[POINTS].strides[2];
    views->dropped = NULL;
    return 0;
fail_out:
    PyBuffer_Release(&view[OUT]);
fail_cameras:
    PyBuffer_Release(&view[CAMERAS]);
fail_points:
    PyBuffer_Release(&view[POINTS]);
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
    PyObject *obj[COMMON], *start_obj = Py_None, *result = NULL;
    Py_buffer view[COMMON + 1];
    int homogeneous, max_iterations, held, failed = 0;
    double tol, *damping = NULL;
    Py_ssize_t n, untrusted = 0;
    Views views;
    (void)module;

    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "OOOOpid|O:solve", keywords, &obj[POINTS], &obj[CAMERAS],
                                     &obj[OUT], &obj[COUNTS], &homogeneous, &max_iterations, &tol, &start_obj))
        return NULL;
    if (get_common("solve", obj, view, &views, max_iterations, tol,
                   homogeneous && start_obj != Py_None ? "a start is given, so homogeneous must be false" : NULL) < 0)
        return NULL;
    held = COMMON;
    n = view[POINTS].shape[1];
    if (start_obj != Py_None) {
        const Py_ssize_t shape[2] = {n, 3};
        if (get_array("solve", start_obj, &view[COMMON], PyBUF_STRIDES, "start", 2, shape, FLOAT64,
                      "None or an (N, 3) array of float64, N the points of points2d") < 0)
            goto done;
        held++;
    }

    Py_BEGIN_ALLOW_THREADS
    if (max_iterations > 0 && n > 0) {
        damping = PyMem_RawCalloc((size_t)n, sizeof *damping);
        failed = damping == NULL;
    }
    if (!failed)
        untrusted = solve_points(&views, n, homogeneous, held > COMMON ? &view[COMMON] : NULL, max_iterations, tol,
                                 view[OUT].buf, view[COUNTS].buf, damping, NULL);
    PyMem_RawFree(damping);
    Py_END_ALLOW_THREADS

    result = failed ? PyErr_NoMemory() : PyLong_FromSsize_t(untrusted);
done:
    release(view, held);
    return result;
}

PyDoc_STRVAR(drop_doc,
             "drop(points2d, cameras, out, counts, dropped, homogeneous, max_iterations, tol, limit, points=None)\n"
             "    -> list\n\n"
             "Drop outlier rays of N points solved by `solve` (its arguments, with `dropped` after `counts` and no\n"
             "`start`; `out` and `counts` its results, in and out), point by point without the interpreter lock:\n"
             "while the largest reprojection error of a point's rays exceeds `limit` (px), at most C - 2 times a\n"
             "point, that ray is marked in\n"
             "`dropped` ((N, C) bool, C-contiguous, in and out: rays marked are taken as unseen and count against\n"
             "the C - 2) and the point solved again from its other rays as `solve` would. The points looked at are\n"
             "those whose residuals allow such a ray (RMS x sqrt(count) > limit), or every one of `points` ((K,)\n"
             "int64 indices), whose rows of `out` need only hold X, Y, Z (its residuals are computed there). Returns\n"
             "the indices of the points left NaN because the homogeneous solution from their remaining rays was not\n"
             "trusted: the caller solves them otherwise and passes them as `points`.");

static PyObject *drop(PyObject *module, PyObject *args, PyObject *kwargs)
{
    enum { DROPPED = COMMON, POINT_INDICES };
    static char *keywords[] = {"points2d", "cameras", "out", "counts", "dropped", "homogeneous", "max_iterations",
                               "tol", "limit", "points", NULL};
    PyObject *obj[COMMON], *dropped_obj, *points_obj = Py_None, *result = NULL;
    Py_buffer view[COMMON + 2];
    int homogeneous, max_iterations, held, failed = 0;
    double tol, limit;
    Py_ssize_t n, k = 0, n_pending = 0;
    const int64_t *points = NULL;
    int64_t *pending = NULL;
    Views views;
    (void)module;

    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "OOOOOpidd|O:drop", keywords, &obj[POINTS], &obj[CAMERAS],
                                     &obj[OUT], &obj[COUNTS], &dropped_obj, &homogeneous, &max_iterations, &tol,
                                     &limit, &points_obj))
        return NULL;
    if (get_common("drop", obj, view, &views, max_iterations, tol,
                   limit >= 0 ? NULL : "limit must be a number >= 0") < 0)
        return NULL;
    held = COMMON;
    n = view[POINTS].shape[1];
    {
        const Py_ssize_t shape[2] = {n, views.n_cameras};
        if (get_array("drop", dropped_obj, &view[DROPPED], PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE, "dropped", 2, shape,
                      BOOL, "a writable C-contiguous (N, C) array of bool, N the points and C the cameras of "
                      "points2d") < 0)
            goto done;
    }
    held++;
    if (points_obj != Py_None) {
        const Py_ssize_t any = -1;
        if (get_array("drop", points_obj, &view[POINT_INDICES], PyBUF_C_CONTIGUOUS, "points", 1, &any, INT64,
                      "None or a C-contiguous (K,) array of int64") < 0)
            goto done;
        held++;
        points = view[POINT_INDICES].buf;
        k = view[POINT_INDICES].shape[0];
        for (Py_ssize_t i = 0; i < k; i++)
            if (points[i] < 0 || points[i] >= n) {
                PyErr_Format(PyExc_IndexError, "drop: points[%zd] is %lld, not one of the %zd points", i,
                             (long long)points[i], n);
                goto done;
            }
    }

    views.dropped = view[DROPPED].buf;
    Py_BEGIN_ALLOW_THREADS
    if (n > 0) {
        pending = PyMem_RawMalloc((size_t)n * sizeof *pending);
        failed = pending == NULL;
    }
    if (!failed) {
        double *out = view[OUT].buf;
        const int64_t *counts = view[COUNTS].buf;
        for (Py_ssize_t i = 0; i < (points != NULL ? k : n); i++) {
            const Py_ssize_t p = points != NULL ? (Py_ssize_t)points[i] : i;
            if (points == NULL && !(out[3 * n + p] * sqrt((double)counts[p]) > limit))
                continue; /* its rays' errors are all within the limit (or it is NaN) */
            if (drop_point(&views, n, p, homogeneous, max_iterations, tol, limit, out, view[COUNTS].buf,
                           view[DROPPED].buf))
                pending[n_pending++] = p;
        }
    }
    Py_END_ALLOW_THREADS

    if (failed) {
        PyErr_NoMemory();
        goto done;
    }
    result = PyList_New(n_pending);
    for (Py_ssize_t i = 0; result != NULL && i < n_pending; i++) {
        PyObject *index = PyLong_FromLongLong((long long)pending[i]);
        if (index == NULL)
            Py_CLEAR(result);
        else
            PyList_SET_ITEM(result, i, index);
    }
done:
    PyMem_RawFree(pending);
    release(view, held);
    return result;
}

static PyMethodDef methods[] = {
    {"solve", (PyCFunction)(void (*)(void))solve, METH_VARARGS | METH_KEYWORDS, solve_doc},
    {"drop", (PyCFunction)(void (*)(void))drop, METH_VARARGS | METH_KEYWORDS, drop_doc},
    {NULL, NULL, 0, NULL},
};

MOCAPD_MODULE(_triangulate, "The triangulation's per-point work: start, refinement, residuals and outlier rays "
               "(daemon/stages/reconstruct/triangulate.py).")
