/* Reading and writing the Python objects a kernel shares with its Python code (the kernels of ecu/core/_native):
 * floats, ints and truth values of arguments, attributes and list items, and list items
 * written back only when they changed.
 *
 * What must hold: each reader returns 0 with the value, or -1 with the Python exception set, and holds no
 * reference after it returns; each writer into a list is given an exact list of the index's size (the caller
 * checked it), so the unchecked PyList_GET_ITEM / PyList_SET_ITEM are in bounds. A float item is replaced only when
 * its bits change (memcmp: -0.0 and 0.0 differ, a NaN equals itself), so that a list the Python code or the
 * application holds keeps its objects while nothing changes. */
#ifndef ABS_HIL_PY_ITEMS_H
#define ABS_HIL_PY_ITEMS_H

#include <Python.h>
#include <string.h>

/* a kernel includes these helpers whole and uses some: the others are no warning */
#if defined(__GNUC__) || defined(__clang__)
#define PY_ITEMS_FN static __attribute__((unused))
#else
#define PY_ITEMS_FN static
#endif

PY_ITEMS_FN int as_double(PyObject *o, double *out)
{
    *out = PyFloat_AsDouble(o);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

/* an index past a list's or tuple's end: IndexError, as the Python item access raises */
PY_ITEMS_FN int item_out_of_range(void)
{
    PyErr_SetString(PyExc_IndexError, "index out of range");
    return -1;
}

PY_ITEMS_FN int item_double(PyObject *seq, Py_ssize_t i, double *out)  /* list, tuple or any sequence */
{
    if (PyList_CheckExact(seq))
        return i < PyList_GET_SIZE(seq) ? as_double(PyList_GET_ITEM(seq, i), out) : item_out_of_range();
    if (PyTuple_CheckExact(seq))
        return i < PyTuple_GET_SIZE(seq) ? as_double(PyTuple_GET_ITEM(seq, i), out) : item_out_of_range();
    PyObject *o = PySequence_GetItem(seq, i);
    if (o == NULL)
        return -1;
    int rc = as_double(o, out);
    Py_DECREF(o);
    return rc;
}

PY_ITEMS_FN int item_truth(PyObject *seq, Py_ssize_t i, int *out)
{
    PyObject *o;
    if (PyList_CheckExact(seq)) {
        if (i >= PyList_GET_SIZE(seq))
            return item_out_of_range();
        o = PyList_GET_ITEM(seq, i);
    } else if (PyTuple_CheckExact(seq)) {
        if (i >= PyTuple_GET_SIZE(seq))
            return item_out_of_range();
        o = PyTuple_GET_ITEM(seq, i);
    } else {
        o = PySequence_GetItem(seq, i);
        if (o == NULL)
            return -1;
        *out = PyObject_IsTrue(o);
        Py_DECREF(o);
        return *out < 0 ? -1 : 0;
    }
    *out = PyObject_IsTrue(o);
    return *out < 0 ? -1 : 0;
}

PY_ITEMS_FN int attr_double(PyObject *obj, PyObject *name, double *out)
{
    PyObject *o = PyObject_GetAttr(obj, name);
    if (o == NULL)
        return -1;
    int rc = as_double(o, out);
    Py_DECREF(o);
    return rc;
}

PY_ITEMS_FN int attr_long(PyObject *obj, PyObject *name, long *out)
{
    PyObject *o = PyObject_GetAttr(obj, name);
    if (o == NULL)
        return -1;
    *out = PyLong_AsLong(o);
    Py_DECREF(o);
    return (*out == -1 && PyErr_Occurred()) ? -1 : 0;
}

PY_ITEMS_FN void list_set(PyObject *list, Py_ssize_t i, PyObject *o)  /* steals o */
{
    PyObject *old = PyList_GET_ITEM(list, i);
    PyList_SET_ITEM(list, i, o);
    Py_XDECREF(old);
}

PY_ITEMS_FN int put_double(PyObject *list, Py_ssize_t i, double x)
{
    PyObject *cur = PyList_GET_ITEM(list, i);
    if (PyFloat_CheckExact(cur)) {
        double was = PyFloat_AS_DOUBLE(cur);
        if (memcmp(&x, &was, sizeof x) == 0)
            return 0;
    }
    PyObject *f = PyFloat_FromDouble(x);
    if (f == NULL)
        return -1;
    list_set(list, i, f);
    return 0;
}

PY_ITEMS_FN int put_long(PyObject *list, Py_ssize_t i, long x)
{
    PyObject *cur = PyList_GET_ITEM(list, i);
    if (PyLong_CheckExact(cur)) {
        long was = PyLong_AsLong(cur);
        if (was == x && !PyErr_Occurred())
            return 0;
        PyErr_Clear();
    }
    PyObject *o = PyLong_FromLong(x);
    if (o == NULL)
        return -1;
    list_set(list, i, o);
    return 0;
}

/* *out = the truth of list[i] (put_bool's reverse): 0, or -1 with the exception set */
PY_ITEMS_FN int load_bool(PyObject *list, Py_ssize_t i, int *out)
{
    const int t = PyObject_IsTrue(PyList_GET_ITEM(list, i));
    if (t < 0)
        return -1;
    *out = t;
    return 0;
}

PY_ITEMS_FN void put_bool(PyObject *list, Py_ssize_t i, int x)
{
    PyObject *b = x ? Py_True : Py_False;
    if (PyList_GET_ITEM(list, i) == b)
        return;
    Py_INCREF(b);
    list_set(list, i, b);
}

PY_ITEMS_FN PyObject *call0(PyObject *obj, PyObject *name)  /* obj.name(): a new reference, or NULL */
{
    PyObject *args[1] = {obj};
    return PyObject_VectorcallMethod(name, args, 1 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
}

PY_ITEMS_FN void set_obj(PyObject **slot, PyObject *o)  /* *slot = o: a reference to o taken, the old released */
{
    Py_INCREF(o);
    Py_XSETREF(*slot, o);
}

#endif
