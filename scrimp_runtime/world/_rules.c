/* Compiled joint-move check of scrimp_runtime.world.rules (an optional extension: without a C compiler
 * the numpy form is used, with the same report; tests compare the two).
 *
 * check_joint_move(positions, actions, padded, height, width, targets, hit, vertex_group, swaps) -> int | None
 *     rules.check_joint_move for ``positions`` (int64 N*2) and ``actions`` (int64 N) on a map whose
 *     ``padded`` obstacle grid (uint8 (height+2)*(width+2), a blocked border) is GridMap's: writes
 *     ``targets`` (int64 N*2, bumps undone), ``hit`` (uint8 N), ``vertex_group`` (int64 N: a dense
 *     numbering of the contested cells in row-major order, -1 for agents in no vertex conflict) and the
 *     swap pairs (i, j), i < j, by ascending i, into the first rows of ``swaps`` (int64 at least N/2*2),
 *     and returns how many there are. Returns None, writing nothing meaningful, when the inputs are
 *     outside what the rules define (an action outside 0..4, a position off the map, two agents on one
 *     cell): the numpy form then answers them as it does.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>

typedef struct {
    int64_t cell; /* row-major index */
    int64_t agent;
} Entry;

static int by_cell_then_agent(const void *a, const void *b) {
    const Entry *x = (const Entry *)a, *y = (const Entry *)b;
    if (x->cell != y->cell) return x->cell < y->cell ? -1 : 1;
    return x->agent < y->agent ? -1 : x->agent > y->agent;
}

static const int64_t DELTA_ROW[5] = {0, -1, 1, 0, 0}, DELTA_COL[5] = {0, 0, 0, -1, 1}; /* rules.ACTION_DELTAS, as _pibt.c has them */

/* The agent standing on ``cell`` (positions sorted by cell, distinct), or -1. */
static int64_t occupant(const Entry *at, Py_ssize_t n, int64_t cell) {
    Py_ssize_t low = 0, high = n;
    while (low < high) {
        const Py_ssize_t middle = low + (high - low) / 2;
        if (at[middle].cell < cell) low = middle + 1;
        else high = middle;
    }
    return low < n && at[low].cell == cell ? at[low].agent : -1;
}

static PyObject *check_joint_move(PyObject *self, PyObject *args) {
    Py_buffer positions, actions, padded, targets, hit, groups, swaps;
    Py_ssize_t height, width;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*nnw*w*w*w*", &positions, &actions, &padded, &height, &width, &targets, &hit, &groups, &swaps))
        return NULL;
    PyObject *result = NULL;
    Entry *entries = NULL;
    const Py_ssize_t n = actions.len / (Py_ssize_t)sizeof(int64_t);
    if (height < 1 || width < 1 || actions.len % (Py_ssize_t)sizeof(int64_t) != 0 ||
        positions.len != n * 2 * (Py_ssize_t)sizeof(int64_t) || padded.len != (height + 2) * (width + 2) ||
        targets.len != positions.len || hit.len != n || groups.len != n * (Py_ssize_t)sizeof(int64_t) ||
        swaps.len < (n / 2) * 2 * (Py_ssize_t)sizeof(int64_t)) {
        PyErr_SetString(PyExc_ValueError,
                        "buffer sizes disagree: positions and targets N*2 int64, actions and vertex_group N int64, hit N uint8, "
                        "padded (height+2)*(width+2) uint8, swaps at least N/2*2 int64");
        goto done;
    }
    const int64_t *position = (const int64_t *)positions.buf, *action = (const int64_t *)actions.buf;
    const uint8_t *blocked = (const uint8_t *)padded.buf;
    int64_t *target = (int64_t *)targets.buf, *group = (int64_t *)groups.buf, *pair = (int64_t *)swaps.buf;
    uint8_t *bumped = (uint8_t *)hit.buf;
    for (Py_ssize_t i = 0; i < n; i++)
        if (action[i] < 0 || action[i] > 4 || position[2 * i] < 0 || position[2 * i] >= height || position[2 * i + 1] < 0 ||
            position[2 * i + 1] >= width) {
            result = Py_None;  /* outside the rules: the numpy form's answer */
            goto done;
        }
    entries = (Entry *)malloc(sizeof(Entry) * (size_t)(2 * n + 1));
    if (entries == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    Entry *by_target = entries, *by_position = entries + n;
    for (Py_ssize_t i = 0; i < n; i++) {
        const int64_t row = position[2 * i], col = position[2 * i + 1];
        const int64_t r = row + DELTA_ROW[action[i]], c = col + DELTA_COL[action[i]];
        const int bump = blocked[(r + 1) * (width + 2) + (c + 1)] != 0;
        bumped[i] = (uint8_t)bump;
        target[2 * i] = bump ? row : r;
        target[2 * i + 1] = bump ? col : c;
        by_target[i] = (Entry){target[2 * i] * width + target[2 * i + 1], i};
        by_position[i] = (Entry){row * width + col, i};
        group[i] = -1;
    }
    qsort(by_position, (size_t)n, sizeof(Entry), by_cell_then_agent);
    for (Py_ssize_t k = 1; k < n; k++)
        if (by_position[k].cell == by_position[k - 1].cell) {
            result = Py_None;  /* two agents on one cell: outside the rules */
            goto done;
        }
    /* vertex conflicts: runs of one target cell, numbered in the cells' order */
    qsort(by_target, (size_t)n, sizeof(Entry), by_cell_then_agent);
    int64_t next_group = 0;
    for (Py_ssize_t k = 0; k < n;) {
        Py_ssize_t end = k + 1;
        while (end < n && by_target[end].cell == by_target[k].cell) end++;
        if (end - k > 1) {
            for (Py_ssize_t m = k; m < end; m++) group[by_target[m].agent] = next_group;
            next_group++;
        }
        k = end;
    }
    /* swaps: i moves onto j's cell and j onto i's */
    Py_ssize_t count = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const int64_t into = target[2 * i] * width + target[2 * i + 1], from = position[2 * i] * width + position[2 * i + 1];
        if (into == from) continue;
        const int64_t j = occupant(by_position, n, into);
        if (j > i && target[2 * j] * width + target[2 * j + 1] == from) {
            pair[2 * count] = i;
            pair[2 * count + 1] = j;
            count++;
        }
    }
    result = PyLong_FromSsize_t(count);
done:
    if (result == Py_None) Py_INCREF(result);
    free(entries);
    PyBuffer_Release(&positions);
    PyBuffer_Release(&actions);
    PyBuffer_Release(&padded);
    PyBuffer_Release(&targets);
    PyBuffer_Release(&hit);
    PyBuffer_Release(&groups);
    PyBuffer_Release(&swaps);
    return result;
}

static PyMethodDef methods[] = {
    {"check_joint_move", check_joint_move, METH_VARARGS,
     "check_joint_move(positions, actions, padded, height, width, targets, hit, vertex_group, swaps): the joint move's report; "
     "the number of swap pairs, or None outside the rules."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_rules", "Compiled joint-move check (scrimp_runtime.world.rules).", -1, methods};

PyMODINIT_FUNC PyInit__rules(void) { return PyModule_Create(&module); }
