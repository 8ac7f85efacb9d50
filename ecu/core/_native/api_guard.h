/* The guard of a kernel's direct calls into another kernel's C API (controller_kernel.c into the estimator's,
 * four_channel_kernel.c into the controller's, the reference speed's and the peak seeking's; the *_api.h headers).
 *
 * The C function is called only where Python would run that very function, so the results are the same bit for bit
 * either way: the object is an instance of the API's type (or of a subclass that hooks no attribute access); each
 * name the caller uses (methods it calls, attributes it reads or writes through the API) resolves on the object's
 * type to the descriptor the compiled type defines (no subclass overrides it); and the instance's own attributes
 * hide none of the methods. A method is a non-data descriptor, which an instance attribute of its name hides in
 * Python's attribute lookup; a member or getset is a data descriptor, which wins over the instance's dict, so only
 * the former are looked up there. Any other object is called through its Python methods and attributes.
 *
 * A call site keeps what is its own: a static ApiGuard with the capsule's name and the names it guards, imported
 * once at module init (API_GUARD_IMPORT) into a pointer of its API's struct type; then api_guard_applies(guard, obj)
 * before each call. */
#ifndef ABS_HIL_API_GUARD_H
#define ABS_HIL_API_GUARD_H

#include <Python.h>
#include <stddef.h>

#define API_GUARD_MAX_NAMES 8  /* a call site's names at most (the compiler warns on an initializer with more) */

typedef struct {
    /* given by the call site */
    const char *capsule;                     /* the capsule's name (the *_API_CAPSULE of its header) */
    const char *names[API_GUARD_MAX_NAMES];  /* the guarded methods and attributes; NULL after the last */
    /* set by api_guard_import */
    const void *api;                         /* the capsule's API struct, or NULL: every call goes through Python */
    PyTypeObject *type;                      /* the API's type */
    int n_names;
    PyObject *name[API_GUARD_MAX_NAMES];     /* names[k], interned */
    PyObject *descr[API_GUARD_MAX_NAMES];    /* the type's own descriptor of names[k] (a reference held) */
    int n_methods;
    PyObject *method[API_GUARD_MAX_NAMES];   /* the names of non-data descriptors (methods): an instance's own
                                              * attribute of such a name hides it */
} ApiGuard;

/* Imports g's capsule and looks its names up on the API's type (kept type_offset bytes into the API struct).
 * 0 with g->api set; or 0 with g->api NULL when the capsule's module is not built or its type lacks a name (then
 * every call goes through Python); -1 with an exception set when a name cannot be interned. */
static int api_guard_import(ApiGuard *g, size_t type_offset)
{
    g->api = NULL;
    g->type = NULL;
    g->n_methods = 0;
    for (g->n_names = 0; g->n_names < API_GUARD_MAX_NAMES && g->names[g->n_names] != NULL; g->n_names++)
        if (!(g->name[g->n_names] = PyUnicode_InternFromString(g->names[g->n_names])))
            return -1;
    const void *api = PyCapsule_Import(g->capsule, 0);
    if (api == NULL) {
        PyErr_Clear();
        return 0;
    }
    PyTypeObject *type = *(PyTypeObject *const *)((const char *)api + type_offset);
    for (int k = 0; k < g->n_names; k++) {
        PyObject *d = PyDict_GetItemWithError(type->tp_dict, g->name[k]);
        if (d == NULL) {
            PyErr_Clear();
            while (k-- > 0)
                Py_CLEAR(g->descr[k]);
            return 0;
        }
        Py_INCREF(d);
        g->descr[k] = d;
    }
    for (int k = 0; k < g->n_names; k++)
        if (Py_TYPE(g->descr[k])->tp_descr_set == NULL)
            g->method[g->n_methods++] = g->name[k];
    g->type = type;
    g->api = api;
    return 0;
}

/* api_guard_import(&guard, ...) for the API struct type Api (its member `type` is the API's type), then out =
 * guard.api as a const Api *: 0, or -1 with an exception set. */
#define API_GUARD_IMPORT(guard, Api, out) \
    (api_guard_import(&(guard), offsetof(Api, type)) < 0 ? -1 : ((out) = (const Api *)(guard).api, 0))

/* 1: obj's guarded calls go to the API's C functions; 0: they go through Python; -1: an error is set. */
static inline int api_guard_applies(const ApiGuard *g, PyObject *obj)
{
    if (g->api == NULL || !PyObject_TypeCheck(obj, g->type))
        return 0;
    PyTypeObject *t = Py_TYPE(obj);
    /* a subclass's __getattribute__ / __getattr__ / __setattr__ (a slot of its own) sees every attribute access
     * Python makes; the C functions would bypass it */
    if (t != g->type && (t->tp_getattro != g->type->tp_getattro || t->tp_setattro != g->type->tp_setattro))
        return 0;
    const int n_names = g->n_names, n_methods = g->n_methods;
    for (int k = 0; k < n_names; k++)
        if (_PyType_Lookup(t, g->name[k]) != g->descr[k])
            return 0;
    PyObject **dict = _PyObject_GetDictPtr(obj);
    if (dict != NULL && *dict != NULL)
        for (int k = 0; k < n_methods; k++) {
            if (PyDict_GetItemWithError(*dict, g->method[k]) != NULL)
                return 0;
            if (PyErr_Occurred())
                return -1;
        }
    return 1;
}

#endif
