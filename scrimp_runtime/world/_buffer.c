/* Compiled episodic buffer of scrimp_runtime.world.episodic_buffer (an optional extension: without a C
 * compiler the numpy form is used, with the same results; tests compare the two).
 *
 * min_distance(positions, sizes, capacity, rows, cells, out)
 *     For each i, the Euclidean distance from ``cells[i]`` (float64 R*2) to the nearest of the first
 *     ``sizes[rows[i]]`` positions remembered by agent ``rows[i]`` (infinity when it remembers none):
 *     ``positions`` is the float64 N*capacity*2 memory, ``sizes`` int64 N, ``rows`` int64 R; ``out``
 *     float64 R. The square root of the smallest squared distance, as EpisodicBuffer.min_distance
 *     computes it (the squares are of whole cells: exact).
 *
 * step(positions, sizes, capacity, rows, cells, on_goal, thresholds, slot_uniforms, rho, novel, familiar, reward, nearest)
 *     EpisodicBuffer.step for the agents ``rows``: ``nearest`` as above (before storing); ``reward`` 0
 *     on the goal (``on_goal``, uint8 R), else ``novel`` when ``nearest >= thresholds[i]`` and
 *     ``familiar`` otherwise; an agent off its goal with ``nearest >= rho`` stores its cell, in slot
 *     ``sizes[row]`` or, when full, in slot ``min(int(slot_uniforms[i] * capacity), capacity - 1)``.
 *     ``positions`` and ``sizes`` are written in place. As numpy's assignment: every row is scored and
 *     given its slot from the memory of the step's start, then stored in order (for a row listed twice,
 *     the last write wins).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

static double nearest_of(const double *positions, const int64_t *sizes, Py_ssize_t capacity, int64_t row, const double *cell) {
    const double *stored = positions + row * capacity * 2;
    double best = INFINITY;
    for (int64_t s = 0; s < sizes[row]; s++) {
        const double dr = stored[2 * s] - cell[0], dc = stored[2 * s + 1] - cell[1];
        const double squared = dr * dr + dc * dc;
        if (squared < best) best = squared;
    }
    return sqrt(best);
}

/* Every row in 0..N-1 and every size in 0..capacity: else an IndexError. */
static int check_rows(const int64_t *sizes, Py_ssize_t n, Py_ssize_t capacity, const int64_t *rows, Py_ssize_t r) {
    for (Py_ssize_t i = 0; i < r; i++)
        if (rows[i] < 0 || rows[i] >= n || sizes[rows[i]] < 0 || sizes[rows[i]] > capacity) {
            PyErr_SetString(PyExc_IndexError, "a row is out of range or its size exceeds the capacity");
            return 0;
        }
    return 1;
}

static PyObject *min_distance(PyObject *self, PyObject *args) {
    Py_buffer positions, sizes, rows, cells, out;
    Py_ssize_t capacity;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*ny*y*w*", &positions, &sizes, &capacity, &rows, &cells, &out)) return NULL;
    PyObject *result = NULL;
    const Py_ssize_t n = sizes.len / (Py_ssize_t)sizeof(int64_t), r = rows.len / (Py_ssize_t)sizeof(int64_t);
    if (capacity < 1 || sizes.len % (Py_ssize_t)sizeof(int64_t) != 0 || rows.len % (Py_ssize_t)sizeof(int64_t) != 0 ||
        positions.len != n * capacity * 2 * (Py_ssize_t)sizeof(double) || cells.len != r * 2 * (Py_ssize_t)sizeof(double) ||
        out.len != r * (Py_ssize_t)sizeof(double)) {
        PyErr_SetString(PyExc_ValueError, "buffer sizes disagree: positions N*capacity*2 float64, sizes N int64, rows R int64, cells R*2 and out R float64");
        goto done;
    }
    const int64_t *size = (const int64_t *)sizes.buf, *row = (const int64_t *)rows.buf;
    if (!check_rows(size, n, capacity, row, r)) goto done;
    const double *memory = (const double *)positions.buf, *cell = (const double *)cells.buf;
    double *nearest = (double *)out.buf;
    for (Py_ssize_t i = 0; i < r; i++) nearest[i] = nearest_of(memory, size, capacity, row[i], cell + 2 * i);
    result = Py_None;
    Py_INCREF(result);
done:
    PyBuffer_Release(&positions);
    PyBuffer_Release(&sizes);
    PyBuffer_Release(&rows);
    PyBuffer_Release(&cells);
    PyBuffer_Release(&out);
    return result;
}

static PyObject *step(PyObject *self, PyObject *args) {
    Py_buffer positions, sizes, rows, cells, on_goal, thresholds, slot_uniforms, reward, nearest;
    Py_ssize_t capacity;
    double rho, novel, familiar;
    (void)self;
    if (!PyArg_ParseTuple(args, "w*w*ny*y*y*y*y*dddw*w*", &positions, &sizes, &capacity, &rows, &cells, &on_goal, &thresholds, &slot_uniforms, &rho,
                          &novel, &familiar, &reward, &nearest))
        return NULL;
    PyObject *result = NULL;
    const Py_ssize_t n = sizes.len / (Py_ssize_t)sizeof(int64_t), r = rows.len / (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t floats = r * (Py_ssize_t)sizeof(double);
    if (capacity < 1 || sizes.len % (Py_ssize_t)sizeof(int64_t) != 0 || rows.len % (Py_ssize_t)sizeof(int64_t) != 0 ||
        positions.len != n * capacity * 2 * (Py_ssize_t)sizeof(double) || cells.len != 2 * floats || on_goal.len != r || thresholds.len != floats ||
        slot_uniforms.len != floats || reward.len != floats || nearest.len != floats) {
        PyErr_SetString(PyExc_ValueError, "buffer sizes disagree: positions N*capacity*2 float64, sizes N int64, rows R int64, cells R*2 float64, "
                                          "on_goal R uint8, thresholds, slot_uniforms, reward and nearest R float64");
        goto done;
    }
    int64_t *size = (int64_t *)sizes.buf;
    const int64_t *row = (const int64_t *)rows.buf;
    if (!check_rows(size, n, capacity, row, r)) goto done;
    double *memory = (double *)positions.buf, *earned = (double *)reward.buf, *near = (double *)nearest.buf;
    const double *cell = (const double *)cells.buf, *tau = (const double *)thresholds.buf, *uniform = (const double *)slot_uniforms.buf;
    const uint8_t *goal = (const uint8_t *)on_goal.buf;
    int64_t *slot = (int64_t *)malloc(sizeof(int64_t) * (size_t)(2 * r + 1)), *grown = slot + r;
    if (!slot) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t i = 0; i < r; i++) {
        const int64_t a = row[i];
        near[i] = nearest_of(memory, size, capacity, a, cell + 2 * i);
        earned[i] = goal[i] ? 0.0 : (near[i] >= tau[i] ? novel : familiar);
        slot[i] = -1;  /* not stored */
        if (goal[i] || !(near[i] >= rho)) continue;
        slot[i] = size[a];
        if (slot[i] >= capacity) {
            if (!(uniform[i] >= 0.0 && uniform[i] < 1.0)) {
                free(slot);
                PyErr_SetString(PyExc_ValueError, "slot_uniforms must lie in [0, 1)");
                goto done;
            }
            slot[i] = (int64_t)(uniform[i] * (double)capacity);
            if (slot[i] > capacity - 1) slot[i] = capacity - 1;
        }
        grown[i] = size[a] + 1 < capacity ? size[a] + 1 : capacity;
    }
    for (Py_ssize_t i = 0; i < r; i++) {
        if (slot[i] < 0) continue;
        memory[(row[i] * capacity + slot[i]) * 2] = cell[2 * i];
        memory[(row[i] * capacity + slot[i]) * 2 + 1] = cell[2 * i + 1];
        size[row[i]] = grown[i];
    }
    free(slot);
    result = Py_None;
    Py_INCREF(result);
done:
    PyBuffer_Release(&positions);
    PyBuffer_Release(&sizes);
    PyBuffer_Release(&rows);
    PyBuffer_Release(&cells);
    PyBuffer_Release(&on_goal);
    PyBuffer_Release(&thresholds);
    PyBuffer_Release(&slot_uniforms);
    PyBuffer_Release(&reward);
    PyBuffer_Release(&nearest);
    return result;
}

static PyMethodDef methods[] = {
    {"min_distance", min_distance, METH_VARARGS, "min_distance(positions, sizes, capacity, rows, cells, out): each cell's distance to its agent's memory."},
    {"step", step, METH_VARARGS,
     "step(positions, sizes, capacity, rows, cells, on_goal, thresholds, slot_uniforms, rho, novel, familiar, reward, nearest): score and store."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_buffer", "Compiled episodic buffer (scrimp_runtime.world.episodic_buffer).", -1, methods};

PyMODINIT_FUNC PyInit__buffer(void) { return PyModule_Create(&module); }
