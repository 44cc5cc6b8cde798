/* _arrays.h: the checks of the arrays that mocapd's C extensions take through the buffer protocol (included by
 * daemon/stages/reconstruct/_claim.c, daemon/stages/reconstruct/_triangulate.c, daemon/stages/model/_rigidfit.c and sim/_boxes.c). */
#ifndef MOCAPD_ARRAYS_H
#define MOCAPD_ARRAYS_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdio.h>
#include <string.h>

enum Items { FLOAT64, FLOAT32, INT64, BOOL };

/* Whether a buffer's items are `items` (float64, float32, int64 or bool), in native order. */
static inline int has_format(const Py_buffer *view, enum Items items)
{
    const char *f = view->format != NULL ? view->format : "B";
    if (*f == '@' || *f == '=')
        f++;
    if (items == FLOAT64)
        return strcmp(f, "d") == 0;
    if (items == FLOAT32)
        return strcmp(f, "f") == 0;
    if (items == BOOL)
        return view->itemsize == 1 && strcmp(f, "?") == 0;
    return view->itemsize == 8 && (strcmp(f, "q") == 0 || strcmp(f, "l") == 0);
}

/* A view of `obj` (with `flags`) of `ndim` dimensions, `shape` (-1: any length), and `items`; `expected` describes
 * that to a reader, and `function` names the caller. 0, or -1 with an exception set (and no view held). */
static inline int get_array(const char *function, PyObject *obj, Py_buffer *view, int flags, const char *name,
                            int ndim, const Py_ssize_t *shape, enum Items items, const char *expected)
{
    char got[96];
    int length, matches = 1;
    if (PyObject_GetBuffer(obj, view, flags | PyBUF_FORMAT) < 0)
        return -1;
    if (view->ndim != ndim || !has_format(view, items)) {
        PyErr_Format(PyExc_TypeError, "%s: %s must be %s, not %d-D of format '%s'", function, name, expected,
                     view->ndim, view->format != NULL ? view->format : "B");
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
    PyErr_Format(PyExc_ValueError, "%s: %s must be %s, not of shape %s)", function, name, expected, got);
    PyBuffer_Release(view);
    return -1;
}

/* Release the first `held` of the views `view`. */
static inline void release(Py_buffer *view, int held)
{
    while (held > 0)
        PyBuffer_Release(&view[--held]);
}

#endif
