/* Compiled guide searches of scrimp_runtime.planning.guidance (an optional extension: without a C compiler
 * the Python forms are used, with the same results; tests compare the two).
 *
 * field(neighbours, flow, goal, weight, out)
 *     The guide field of one goal: a Dijkstra from the compact free cell ``goal`` over a free-cell graph
 *     of K cells (``neighbours`` int64 K*4 in the order up, down, left, right, the sentinel K for a
 *     missing neighbour) where moving from u into its neighbour v costs 1 + ``weight`` * flow[v][d],
 *     d being the direction from v back to u (``flow`` int32 (K+1)*4: the guide paths that leave v
 *     towards u, the traffic planned against that move). Writes each cell's cost to the goal into
 *     ``out`` (float32 K+1; +inf where the goal cannot be reached and at the sentinel). With a whole
 *     ``weight`` the costs are whole numbers and Dial's buckets order the search, else a binary heap
 *     (the same costs either way). Keeps the GIL.
 *
 * path(neighbours, costs, start, cells, directions) -> length
 *     The guide path down a field ``costs`` (float32 K+1) from ``start``: each step to the neighbour of
 *     least cost (the first in direction order among equal ones) while it is below the cell's own.
 *     Writes the cells left and the direction taken from each into ``cells`` and ``directions`` (int64
 *     K each) and returns how many.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

typedef struct {
    double key;
    int64_t cell;
} Entry;

static void push(Entry *heap, Py_ssize_t *size, double key, int64_t cell) {
    Py_ssize_t i = (*size)++;
    while (i > 0) {
        Py_ssize_t parent = (i - 1) / 2;
        if (heap[parent].key < key || (heap[parent].key == key && heap[parent].cell <= cell)) break;
        heap[i] = heap[parent];
        i = parent;
    }
    heap[i].key = key;
    heap[i].cell = cell;
}

static Entry pop(Entry *heap, Py_ssize_t *size) {
    Entry top = heap[0], last = heap[--(*size)];
    Py_ssize_t i = 0;
    for (;;) {
        Py_ssize_t child = 2 * i + 1;
        if (child >= *size) break;
        if (child + 1 < *size && (heap[child + 1].key < heap[child].key || (heap[child + 1].key == heap[child].key && heap[child + 1].cell < heap[child].cell)))
            child++;
        if (last.key < heap[child].key || (last.key == heap[child].key && last.cell <= heap[child].cell)) break;
        heap[i] = heap[child];
        i = child;
    }
    heap[i] = last;
    return top;
}

/* Dial's buckets when every move costs a whole number (an integral weight): cells by cost in a ring of
 * ``span`` lists, the most a move costs plus one; each entry (cell, cost) is kept in ``pool``. The same
 * costs as the heap's: a Dijkstra's costs do not depend on the order of equal keys. */
static int dial(const int64_t *next, const int32_t *traffic, Py_ssize_t k, int64_t goal, long long weight, long long span, double *best) {
    int64_t *head = malloc((size_t)span * sizeof(int64_t));
    int64_t *link = malloc((size_t)(4 * k + 1) * sizeof(int64_t));
    int64_t *cell = malloc((size_t)(4 * k + 1) * sizeof(int64_t));
    if (head == NULL || link == NULL || cell == NULL) {
        free(head), free(link), free(cell);
        return 0;
    }
    for (long long b = 0; b < span; b++) head[b] = -1;
    Py_ssize_t used = 0, open = 1;
    cell[0] = goal, link[0] = -1, head[0] = 0, used = 1;
    best[goal] = 0.0;
    for (long long at = 0; open > 0; at++) {
        long long b = at % span;
        while (head[b] >= 0) {
            int64_t e = head[b];
            head[b] = link[e];
            open--;
            int64_t v = cell[e];
            if (best[v] != (double)at) continue; /* a cell met again at a lower cost */
            for (int d = 0; d < 4; d++) {
                int64_t u = next[v * 4 + d];
                if (u < 0 || u >= k) continue;
                long long cost = at + 1 + weight * (long long)traffic[v * 4 + d];
                if ((double)cost < best[u]) {
                    best[u] = (double)cost;
                    cell[used] = u, link[used] = head[cost % span], head[cost % span] = used;
                    used++, open++;
                }
            }
        }
    }
    free(head), free(link), free(cell);
    return 1;
}

static int heap_search(const int64_t *next, const int32_t *traffic, Py_ssize_t k, int64_t goal, double weight, double *best) {
    Entry *heap = malloc((size_t)(4 * k + 1) * sizeof(Entry));
    if (heap == NULL) return 0;
    Py_ssize_t size = 0;
    best[goal] = 0.0;
    push(heap, &size, 0.0, goal);
    while (size > 0) {
        Entry e = pop(heap, &size);
        if (e.key > best[e.cell]) continue;
        for (int d = 0; d < 4; d++) {
            int64_t u = next[e.cell * 4 + d];
            if (u < 0 || u >= k) continue;
            double key = e.key + 1.0 + weight * (double)traffic[e.cell * 4 + d];
            if (key < best[u]) {
                best[u] = key;
                push(heap, &size, key, u);
            }
        }
    }
    free(heap);
    return 1;
}

static PyObject *field(PyObject *self, PyObject *args) {
    Py_buffer neighbours, flow, out;
    long long goal;
    double weight;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*Ldw*", &neighbours, &flow, &goal, &weight, &out)) return NULL;
    PyObject *result = NULL;
    double *best = NULL;
    const Py_ssize_t k = neighbours.len / (Py_ssize_t)(4 * sizeof(int64_t));
    if (neighbours.len != k * 4 * (Py_ssize_t)sizeof(int64_t) || flow.len != (k + 1) * 4 * (Py_ssize_t)sizeof(int32_t) ||
        out.len != (k + 1) * (Py_ssize_t)sizeof(float)) {
        PyErr_SetString(PyExc_ValueError, "buffer sizes disagree: neighbours K*4 int64, flow (K+1)*4 int32, out K+1 float32");
        goto done;
    }
    if (goal < 0 || goal >= k) {
        PyErr_SetString(PyExc_IndexError, "the goal is not a cell of the graph");
        goto done;
    }
    if (!(weight >= 0.0) || !isfinite(weight)) {
        PyErr_SetString(PyExc_ValueError, "the weight must be a finite number >= 0");
        goto done;
    }
    const int64_t *next = (const int64_t *)neighbours.buf;
    const int32_t *traffic = (const int32_t *)flow.buf;
    int32_t most = 0;
    for (Py_ssize_t i = 0; i < (k + 1) * 4; i++)
        if (traffic[i] > most) most = traffic[i];
    best = malloc((size_t)(k + 1) * sizeof(double));
    if (best == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t i = 0; i <= k; i++) best[i] = INFINITY;
    int ok;
    if (weight == floor(weight) && weight * (double)most < (double)(1 << 20) && (double)k * (1.0 + weight * (double)most) < 9e15)
        ok = dial(next, traffic, k, goal, (long long)weight, 2 + (long long)weight * most, best);
    else
        ok = heap_search(next, traffic, k, goal, weight, best);
    if (!ok) {
        PyErr_NoMemory();
        goto done;
    }
    float *cost = (float *)out.buf;
    for (Py_ssize_t i = 0; i <= k; i++) cost[i] = (float)best[i];
    result = Py_None;
    Py_INCREF(result);
done:
    free(best);
    PyBuffer_Release(&neighbours);
    PyBuffer_Release(&flow);
    PyBuffer_Release(&out);
    return result;
}

static PyObject *path(PyObject *self, PyObject *args) {
    Py_buffer neighbours, costs, cells, directions;
    long long start;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*Lw*w*", &neighbours, &costs, &start, &cells, &directions)) return NULL;
    PyObject *result = NULL;
    const Py_ssize_t k = neighbours.len / (Py_ssize_t)(4 * sizeof(int64_t));
    if (neighbours.len != k * 4 * (Py_ssize_t)sizeof(int64_t) || costs.len != (k + 1) * (Py_ssize_t)sizeof(float) ||
        cells.len != k * (Py_ssize_t)sizeof(int64_t) || directions.len != cells.len) {
        PyErr_SetString(PyExc_ValueError, "buffer sizes disagree: neighbours K*4 int64, costs K+1 float32, cells and directions K int64");
        goto done;
    }
    if (start < 0 || start >= k) {
        PyErr_SetString(PyExc_IndexError, "the start is not a cell of the graph");
        goto done;
    }
    const int64_t *next = (const int64_t *)neighbours.buf;
    const float *cost = (const float *)costs.buf;
    int64_t *left = (int64_t *)cells.buf, *taken = (int64_t *)directions.buf;
    Py_ssize_t length = 0;
    int64_t u = start;
    while (length < k) {
        int best = -1;
        float here = cost[u];
        for (int d = 0; d < 4; d++) {
            int64_t v = next[u * 4 + d];
            if (v >= 0 && v < k && cost[v] < here) {
                here = cost[v];
                best = d;
            }
        }
        if (best < 0) break;
        left[length] = u;
        taken[length] = best;
        length++;
        u = next[u * 4 + best];
    }
    result = PyLong_FromSsize_t(length);
done:
    PyBuffer_Release(&neighbours);
    PyBuffer_Release(&costs);
    PyBuffer_Release(&cells);
    PyBuffer_Release(&directions);
    return result;
}

static PyMethodDef methods[] = {
    {"field", field, METH_VARARGS, "field(neighbours, flow, goal, weight, out): the guide field of one goal (a Dijkstra over traffic costs)."},
    {"path", path, METH_VARARGS, "path(neighbours, costs, start, cells, directions) -> length: the guide path down a field."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_guide", "Compiled guide searches (scrimp_runtime.planning.guidance).", -1, methods};

PyMODINIT_FUNC PyInit__guide(void) { return PyModule_Create(&module); }
