/* _module.h: the module definition every one of mocapd's C extensions ends with (daemon/stages/_blobscan.c,
 * daemon/stages/reconstruct/_claim.c, daemon/stages/reconstruct/_triangulate.c, daemon/stages/model/_rigidfit.c, sim/_boxes.c). */
#ifndef MOCAPD_MODULE_H
#define MOCAPD_MODULE_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#ifdef Py_GIL_DISABLED
#define MOCAPD_NO_GIL_SLOT {Py_mod_gil, Py_MOD_GIL_NOT_USED}, /* no state of its own */
#else
#define MOCAPD_NO_GIL_SLOT
#endif

/* The module `name` (an identifier: _claim), documented by `doc`, of the functions in the file's `methods` table;
 * it keeps no state, so it needs no interpreter lock of its own on a free-threaded build. */
#define MOCAPD_MODULE(name, doc)                                                                              \
    static PyModuleDef_Slot slots[] = {MOCAPD_NO_GIL_SLOT{0, NULL}};                                          \
    static struct PyModuleDef module_def = {                                                                  \
        PyModuleDef_HEAD_INIT, #name, doc, 0, methods, slots, NULL, NULL, NULL,                               \
    };                                                                                                        \
    PyMODINIT_FUNC PyInit_##name(void) { return PyModuleDef_Init(&module_def); }

#endif
