/* Compiled reading of Planner.step's observations (an optional extension: without a C compiler the
 * Python form of Planner._plain_arrays is used, with the same results; tests compare the two).
 *
 * plain_table(observations, plain_ints, pairs, observation_type, out) -> bool
 *     For a dict ``{id: (cell, goal)}`` whose ids and coordinates are all of a type in the frozenset
 *     ``plain_ints`` (integers that fit int64 exactly), each item an ``observation_type`` (its ``cell``
 *     and ``goal`` attributes) or a pair whose type is in ``pairs``, and every cell and goal a pair of
 *     such a type: writes ``(id, cell row, cell col, goal row, goal col)`` per item, in the dict's
 *     order, into ``out`` (int64 N*5, N = len(observations)) and returns True. Returns False at the
 *     first item that is anything else (the caller then checks item by item and names what is wrong);
 *     raises only when ``out`` has the wrong size. Ranges (negative ids, cells off the map) are the
 *     caller's checks (``on_free_cells``).
 *
 * on_free_cells(table, obstacles, height, width) -> bool
 *     Planner._plain_table's ranges for such a table (int64 N*5): True when every id is non-negative and
 *     every cell and goal lies on the ``height`` x ``width`` map (``obstacles``, uint8 row-major, nonzero
 *     on an obstacle) and off its obstacles.
 *
 * ordered_team(table, labels, width) -> bool
 *     Planner._validate's team checks for such a table (int64 N*5, whose ranges ``on_free_cells``
 *     passed): True when the ids ascend strictly (the team is in the planner's order already), no two
 *     agents report one cell, and each goal lies in its agent's connected region (``labels``, int64
 *     row-major over the map, ``width`` columns). False otherwise, a cell or goal off the map included
 *     (it is checked again here, so that no read leaves ``labels``): the caller then sorts and names
 *     what is wrong.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>

/* ``*value`` from a plain integer (its type in ``plain_ints``); 0 when it is not one or exceeds int64. */
static int plain_int(PyObject *obj, PyObject *plain_ints, int64_t *value) {
    int known = PySet_Contains(plain_ints, (PyObject *)Py_TYPE(obj));
    if (known <= 0) {
        PyErr_Clear();
        return 0;
    }
    PyObject *index = PyNumber_Index(obj);
    if (!index) {
        PyErr_Clear();
        return 0;
    }
    int overflow = 0;
    long long v = PyLong_AsLongLongAndOverflow(index, &overflow);
    Py_DECREF(index);
    if (overflow || (v == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        return 0;
    }
    *value = (int64_t)v;
    return 1;
}

/* The two entries of a tuple or list of length 2 whose type is in ``pairs`` (borrowed); 0 otherwise. */
static int pair_of(PyObject *obj, PyObject *pairs, PyObject **first, PyObject **second) {
    int known = PySet_Contains(pairs, (PyObject *)Py_TYPE(obj));
    if (known <= 0) {
        PyErr_Clear();
        return 0;
    }
    if (PyTuple_CheckExact(obj) && PyTuple_GET_SIZE(obj) == 2) {
        *first = PyTuple_GET_ITEM(obj, 0);
        *second = PyTuple_GET_ITEM(obj, 1);
        return 1;
    }
    if (PyList_CheckExact(obj) && PyList_GET_SIZE(obj) == 2) {
        *first = PyList_GET_ITEM(obj, 0);
        *second = PyList_GET_ITEM(obj, 1);
        return 1;
    }
    return 0;
}

/* A (row, col) pair of plain integers into ``out[0..1]``; 0 otherwise. */
static int plain_cell(PyObject *obj, PyObject *plain_ints, PyObject *pairs, int64_t *out) {
    PyObject *row, *col;
    return pair_of(obj, pairs, &row, &col) && plain_int(row, plain_ints, &out[0]) && plain_int(col, plain_ints, &out[1]);
}

static PyObject *plain_table(PyObject *self, PyObject *args) {
    PyObject *observations, *plain_ints, *pairs, *observation_type;
    Py_buffer out;
    (void)self;
    if (!PyArg_ParseTuple(args, "O!O!O!Ow*", &PyDict_Type, &observations, &PyFrozenSet_Type, &plain_ints, &PyFrozenSet_Type, &pairs,
                          &observation_type, &out))
        return NULL;
    const Py_ssize_t n = PyDict_GET_SIZE(observations);
    if (out.len != n * 5 * (Py_ssize_t)sizeof(int64_t)) {
        PyBuffer_Release(&out);
        PyErr_SetString(PyExc_ValueError, "out must hold len(observations) * 5 int64");
        return NULL;
    }
    int64_t *row = (int64_t *)out.buf;
    Py_ssize_t position = 0;
    PyObject *agent, *item;
    int plain = 1;
    while (plain && PyDict_Next(observations, &position, &agent, &item)) {
        PyObject *cell = NULL, *goal = NULL;
        if (!plain_int(agent, plain_ints, &row[0])) {
            plain = 0;
        } else if ((PyObject *)Py_TYPE(item) == observation_type) {
            cell = PyObject_GetAttrString(item, "cell");
            goal = cell ? PyObject_GetAttrString(item, "goal") : NULL;
            plain = cell && goal && plain_cell(cell, plain_ints, pairs, &row[1]) && plain_cell(goal, plain_ints, pairs, &row[3]);
            PyErr_Clear();
            Py_XDECREF(cell);
            Py_XDECREF(goal);
        } else {
            plain = pair_of(item, pairs, &cell, &goal) && plain_cell(cell, plain_ints, pairs, &row[1]) && plain_cell(goal, plain_ints, pairs, &row[3]);
        }
        row += 5;
    }
    PyBuffer_Release(&out);
    return PyBool_FromLong(plain);
}

static PyObject *on_free_cells(PyObject *self, PyObject *args) {
    Py_buffer table, obstacles;
    Py_ssize_t height, width;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*nn", &table, &obstacles, &height, &width)) return NULL;
    PyObject *result = NULL;
    if (table.len % (5 * (Py_ssize_t)sizeof(int64_t)) != 0 || height < 1 || width < 1 || obstacles.len != height * width) {
        PyErr_SetString(PyExc_ValueError, "table must hold N * 5 int64 and obstacles height * width bytes");
        goto done;
    }
    const int64_t *row = (const int64_t *)table.buf;
    const uint8_t *blocked = (const uint8_t *)obstacles.buf;
    const Py_ssize_t n = table.len / (5 * (Py_ssize_t)sizeof(int64_t));
    int ok = 1;
    for (Py_ssize_t i = 0; ok && i < n; i++, row += 5) {
        if (row[0] < 0) ok = 0;
        for (int k = 1; ok && k < 5; k += 2)
            ok = row[k] >= 0 && row[k] < height && row[k + 1] >= 0 && row[k + 1] < width && !blocked[row[k] * width + row[k + 1]];
    }
    result = PyBool_FromLong(ok);
done:
    PyBuffer_Release(&table);
    PyBuffer_Release(&obstacles);
    return result;
}

static int by_value(const void *a, const void *b) {
    const int64_t x = *(const int64_t *)a, y = *(const int64_t *)b;
    return (x > y) - (x < y);
}

static PyObject *ordered_team(PyObject *self, PyObject *args) {
    Py_buffer table, labels;
    Py_ssize_t width;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*n", &table, &labels, &width)) return NULL;
    PyObject *result = NULL;
    int64_t *cells = NULL;
    const Py_ssize_t n = table.len / (5 * (Py_ssize_t)sizeof(int64_t)), size = labels.len / (Py_ssize_t)sizeof(int64_t);
    if (table.len % (5 * (Py_ssize_t)sizeof(int64_t)) != 0 || labels.len % (Py_ssize_t)sizeof(int64_t) != 0 || width < 1 ||
        size % width != 0) {
        PyErr_SetString(PyExc_ValueError, "table must hold N * 5 int64 and labels height * width int64");
        goto done;
    }
    const int64_t *row = (const int64_t *)table.buf, *label = (const int64_t *)labels.buf;
    const int64_t height = size / width;
    int ok = 1;
    cells = (int64_t *)malloc(sizeof(int64_t) * (size_t)(n + 1));
    if (cells == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t i = 0; ok && i < n; i++) {
        const int64_t *agent = row + 5 * i;
        for (int k = 1; ok && k < 5; k += 2) ok = agent[k] >= 0 && agent[k] < height && agent[k + 1] >= 0 && agent[k + 1] < width;
        ok = ok && (i == 0 || agent[0] > agent[-5]) && label[agent[1] * width + agent[2]] == label[agent[3] * width + agent[4]];
        cells[i] = agent[1] * width + agent[2];
    }
    if (ok) {
        qsort(cells, (size_t)n, sizeof(int64_t), by_value);
        for (Py_ssize_t i = 1; ok && i < n; i++) ok = cells[i] != cells[i - 1];
    }
    result = PyBool_FromLong(ok);
done:
    free(cells);
    PyBuffer_Release(&table);
    PyBuffer_Release(&labels);
    return result;
}

static PyMethodDef methods[] = {
    {"plain_table", plain_table, METH_VARARGS,
     "plain_table(observations, plain_ints, pairs, observation_type, out): Planner.step's plain inputs into out (N*5 int64); False if not plain."},
    {"on_free_cells", on_free_cells, METH_VARARGS,
     "on_free_cells(table, obstacles, height, width): every id non-negative, every cell and goal a free cell of the map."},
    {"ordered_team", ordered_team, METH_VARARGS,
     "ordered_team(table, labels, width): ids ascending, no shared cell, every goal in its agent's region."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_inputs", "Compiled reading of Planner.step's observations.", -1, methods};

PyMODINIT_FUNC PyInit__inputs(void) { return PyModule_Create(&module); }
