/* _boxes: the simulator's writes into its frames, box by box (see sim/render.py).
 *
 * add(frame, corners, patches)
 *
 * Add each of N float32 patches (N, h, w) to the box of frame (H, W) uint8 whose top-left pixel is corners[i] (x, y),
 * in place, one box after another: where boxes overlap, the later patch is added to the sum of the earlier ones, as
 * light adds on a sensor. Each pixel becomes the float32 sum of its value and the patch's, rounded to the nearest
 * integer (ties to even) and saturated to [0, 255]: what cv2.add(frame, patch, dtype=cv2.CV_8U) gives.
 *
 * copy(target, target_corners, source, source_corners, size)
 *
 * Copy the box of size (h, w) at each source_corners[i] (x, y) of source (R, W) uint8 into the box at
 * target_corners[i] of target (R', W): a frame given back its background where its last spots were.
 *
 * Every box must lie inside its image (ValueError otherwise, before anything is written). Both let the interpreter
 * lock go while they write.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdint.h>
#include <string.h>

#include "../daemon/core/_arrays.h"
#include "../daemon/core/_module.h"

/* 1.5 · 2^23: a float32 in [0, 2^22) plus this has no fraction bits left, so the sum is rounded to an integer as the
 * processor rounds (to the nearest, ties to even), and taking it away again is exact. */
static const float ROUNDING = 12582912.0f;

/* 0 when each of the n corners (x, y) puts a box of h × w inside an image of rows × cols; else -1 with an
 * exception naming the first box that does not fit. */
static int check_boxes(const char *function, const int64_t *corners, Py_ssize_t n, Py_ssize_t h, Py_ssize_t w,
                       Py_ssize_t rows, Py_ssize_t cols, const char *image)
{
    for (Py_ssize_t i = 0; i < n; i++) {
        const int64_t x = corners[2 * i], y = corners[2 * i + 1];
        if (x < 0 || y < 0 || x + w > cols || y + h > rows) {
            PyErr_Format(PyExc_ValueError,
                         "%s: box %zd at (%lld, %lld) of %zd x %zd px is not inside the %s of %zd x %zd px", function,
                         i, (long long)x, (long long)y, w, h, image, cols, rows);
            return -1;
        }
    }
    return 0;
}

/* The views, in view[0] and view[1], of `image` (`image_obj`: a C-contiguous (rows, cols) uint8 image, writable if
 * `writable`) and of the top-left corners of its boxes (`corners_obj`: (N, 2) int64, N = n unless n < 0). 0, or -1
 * with an exception set and neither view held. */
static int get_image_and_corners(const char *function, PyObject *image_obj, int writable, const char *image,
                                 PyObject *corners_obj, const char *corners, Py_ssize_t n, Py_buffer view[2])
{
    const int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(image_obj, &view[0], flags) < 0)
        return -1;
    const char *f = view[0].format != NULL ? view[0].format : "B";
    if (view[0].ndim != 2 || view[0].itemsize != 1 || (strcmp(f, "B") != 0 && strcmp(f, "=B") != 0)) {
        PyErr_Format(PyExc_TypeError, "%s: %s must be a 2-D uint8 image", function, image);
        PyBuffer_Release(&view[0]);
        return -1;
    }
    const Py_ssize_t shape[2] = {n, 2};
    if (get_array(function, corners_obj, &view[1], PyBUF_C_CONTIGUOUS, corners, 2, shape, INT64,
                  n < 0 ? "(N, 2) int64" : "(N, 2) int64, one per box of the target") < 0) {
        PyBuffer_Release(&view[0]);
        return -1;
    }
    return 0;
}

static PyObject *add(PyObject *module, PyObject *args)
{
    PyObject *frame_obj, *corners_obj, *patches_obj;
    Py_buffer v[3];
    int held = 0;
    if (!PyArg_ParseTuple(args, "OOO:add", &frame_obj, &corners_obj, &patches_obj))
        return NULL;
    if (get_image_and_corners("add", frame_obj, 1, "frame", corners_obj, "corners", -1, v) < 0)
        return NULL;
    held = 2;
    const Py_ssize_t patches_shape[3] = {v[1].shape[0], -1, -1};
    if (get_array("add", patches_obj, &v[2], PyBUF_C_CONTIGUOUS, "patches", 3, patches_shape, FLOAT32,
                  "(N, h, w) float32, one per corner") < 0)
        goto fail;
    held = 3;
    const Py_ssize_t n = v[2].shape[0], h = v[2].shape[1], w = v[2].shape[2], cols = v[0].shape[1];
    const int64_t *corners = v[1].buf;
    if (check_boxes("add", corners, n, h, w, v[0].shape[0], cols, "frame") < 0)
        goto fail;
    uint8_t *frame = v[0].buf;
    const float *patch = v[2].buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) {
        uint8_t *row = frame + corners[2 * i + 1] * cols + corners[2 * i];
        for (Py_ssize_t r = 0; r < h; r++, row += cols)
            for (Py_ssize_t c = 0; c < w; c++, patch++) {
                float sum = (float)row[c] + *patch;
                sum = sum < 0.0f ? 0.0f : sum > 255.0f ? 255.0f : sum;
                row[c] = (uint8_t)((sum + ROUNDING) - ROUNDING); /* to the nearest integer, ties to even */
            }
    }
    Py_END_ALLOW_THREADS
    release(v, held);
    Py_RETURN_NONE;
fail:
    release(v, held);
    return NULL;
}

static PyObject *copy(PyObject *module, PyObject *args)
{
    PyObject *target_obj, *target_corners_obj, *source_obj, *source_corners_obj;
    Py_ssize_t h, w;
    Py_buffer v[4];
    int held = 0;
    if (!PyArg_ParseTuple(args, "OOOO(nn):copy", &target_obj, &target_corners_obj, &source_obj, &source_corners_obj,
                          &h, &w))
        return NULL;
    if (h < 0 || w < 0) {
        PyErr_Format(PyExc_ValueError, "copy: size must be (h, w) >= 0, not (%zd, %zd)", h, w);
        return NULL;
    }
    if (get_image_and_corners("copy", target_obj, 1, "target", target_corners_obj, "target_corners", -1, v) < 0)
        return NULL;
    held = 2;
    if (get_image_and_corners("copy", source_obj, 0, "source", source_corners_obj, "source_corners", v[1].shape[0],
                              &v[2]) < 0)
        goto fail;
    held = 4;
    if (v[0].shape[1] != v[2].shape[1]) {
        PyErr_Format(PyExc_ValueError, "copy: target and source must be as wide, not %zd and %zd px", v[0].shape[1],
                     v[2].shape[1]);
        goto fail;
    }
    const Py_ssize_t n = v[1].shape[0], cols = v[0].shape[1];
    const int64_t *to = v[1].buf, *from = v[3].buf;
    if (check_boxes("copy", to, n, h, w, v[0].shape[0], cols, "target") < 0 ||
        check_boxes("copy", from, n, h, w, v[2].shape[0], cols, "source") < 0)
        goto fail;
    uint8_t *target = v[0].buf;
    const uint8_t *source = v[2].buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) {
        uint8_t *out = target + to[2 * i + 1] * cols + to[2 * i];
        const uint8_t *in = source + from[2 * i + 1] * cols + from[2 * i];
        for (Py_ssize_t r = 0; r < h; r++, out += cols, in += cols)
            memmove(out, in, (size_t)w);
    }
    Py_END_ALLOW_THREADS
    release(v, held);
    Py_RETURN_NONE;
fail:
    release(v, held);
    return NULL;
}

static PyMethodDef methods[] = {
    {"add", add, METH_VARARGS, "add(frame, corners, patches): add each float32 patch to its box, rounded, saturated"},
    {"copy", copy, METH_VARARGS, "copy(target, target_corners, source, source_corners, size): copy boxes"},
    {NULL, NULL, 0, NULL},
};

MOCAPD_MODULE(_boxes, "The simulator's writes into its frames, box by box (sim/_boxes.c).")
