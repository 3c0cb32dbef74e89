/* Compiled collision shield of scrimp_runtime.planning.pibt (an optional extension: without a C
 * compiler the Python form is used, with the same results; tests compare the two).
 *
 * shield(here, cells, distance, draws, preference, order, num_cells, unreachable, target, first)
 *     One PIBT step without rotations, as pibt.shield runs it with a preference: N agents on the
 *     distinct compact cells ``here`` (int64 N) of a graph of ``num_cells`` K cells; for each agent its
 *     five next cells ``cells`` (int64 N*5, in action order, K where blocked or off the map), their BFS
 *     distances to its goal ``distance`` (int64 N*5, ``unreachable`` where none), keyed draws ``draws``
 *     and ``preference`` (float64 N*5). Each agent's candidates are its usable cells (distance below
 *     ``unreachable`` and preference above zero; "stay" always) ranked by preference (higher first),
 *     then distance, then a cell no agent stands on, then the draw, ties in action order
 *     (CandidateOrder.rank's lexsort). Agents decide in ``order`` (int64 N): each takes its first
 *     candidate not reserved whose occupant, if any, does not close a cycle of moves back into its own
 *     cell, and pushes that occupant out first when it has not decided (priority inheritance, with
 *     backtracking when it cannot leave: joint_move and _decide). Writes each agent's cell into
 *     ``target`` and its first candidate into ``first`` (int64 N). Keeps the GIL: it is short.
 *
 * shield_on_fields(positions, pool, offsets, width, border, index, index_width, draws, preference, order,
 *                  num_cells, unreachable, actions, first)
 *     The same step where the map keeps whole distance fields (DistanceCache.whole_fields): the next
 *     cells and their distances are read here instead of passed in. ``positions`` (int64 N*2) are the
 *     agents' (row, col); the field of agent a is the ``pool`` (int32) entries from ``offsets[a]`` on,
 *     row-major with ``width`` columns and a blocked border of ``border`` >= 1 cells (a move off the map
 *     reads the border); ``index`` (int64, ``index_width`` = W + 2 columns) is
 *     FreeCellGraph.bordered_index, the compact id of each cell with a border of one (K where blocked or
 *     off the map). Writes each agent's action into ``actions`` and its first candidate's action into
 *     ``first`` (int64 N), as pibt.shield returns them.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#define ACTIONS 5
#define STAY 0

typedef struct {
    Py_ssize_t n, k;
    const int64_t *here;
    int64_t *candidates; /* N*5, the ranked usable cells */
    int64_t *count;      /* N */
    int64_t *target;     /* N, -1 undecided */
    int64_t *occupant;   /* K+1: the agent on each cell now, -1 */
    int64_t *reserved;   /* K+1: the agent that reserved each cell, -1 */
} State;

/* Would following ``other`` close a cycle: its chain of decided moves leads into ``agent``'s cell? */
static int closes_cycle(const State *s, int64_t agent, int64_t other) {
    int64_t current = other;
    for (Py_ssize_t step = 0; step < s->n; step++) {
        const int64_t cell = s->target[current];
        if (cell < 0 || cell == s->here[current]) return 0;
        current = s->occupant[cell];
        if (current == agent) return 1;
        if (current < 0) return 0;
    }
    return 0;
}

static int decide(State *s, int64_t agent) {
    const int64_t mine = s->here[agent];
    for (int64_t c = 0; c < s->count[agent]; c++) {
        const int64_t cell = s->candidates[agent * ACTIONS + c];
        if (s->reserved[cell] >= 0) continue;
        const int64_t other = s->occupant[cell];
        if (other >= 0 && other != agent && closes_cycle(s, agent, other)) continue;
        s->reserved[cell] = agent;
        s->target[agent] = cell;
        if (other >= 0 && other != agent && s->target[other] < 0 && !decide(s, other)) continue;
        return 1;
    }
    s->target[agent] = mine;
    s->reserved[mine] = agent;
    return 0;
}

/* numpy's order: -preference ascending with NaN last, then distance, occupied, draw; 0 when equal */
static int compare(double pa, double pb, int64_t da, int64_t db, int oa, int ob, double ra, double rb) {
    const double a = -pa, b = -pb;
    const int na = isnan(a), nb = isnan(b);
    if (na != nb) return na ? 1 : -1;
    if (!na && a != b) return a < b ? -1 : 1;
    if (da != db) return da < db ? -1 : 1;
    if (oa != ob) return oa < ob ? -1 : 1;
    if (ra != rb) return ra < rb ? -1 : 1;
    return 0;
}

/* Rank each agent's usable next cells into s->candidates (its first into firsts[a]) and decide in
 * ``by`` order; s->occupant and s->reserved must be allocated (K + 1), s->candidates and s->count too. */
static void run(State *s, const int64_t *next, const int64_t *dist, const double *draw, const double *pref, const int64_t *by, long long unreachable,
                int64_t *firsts) {
    const Py_ssize_t n = s->n, k = s->k;
    for (Py_ssize_t c = 0; c <= k; c++) s->occupant[c] = s->reserved[c] = -1;
    for (Py_ssize_t a = 0; a < n; a++) s->occupant[s->here[a]] = a;  /* ascending: the larger index stays, as numpy's assignment */
    for (Py_ssize_t a = 0; a < n; a++) {
        int rank[ACTIONS] = {0, 1, 2, 3, 4};
        int occupied[ACTIONS];
        for (int j = 0; j < ACTIONS; j++) occupied[j] = j != STAY && s->occupant[next[a * ACTIONS + j]] >= 0;
        for (int j = 1; j < ACTIONS; j++) {  /* insertion sort: stable, like lexsort */
            const int x = rank[j];
            int i = j - 1;
            while (i >= 0 && compare(pref[a * ACTIONS + x], pref[a * ACTIONS + rank[i]], dist[a * ACTIONS + x], dist[a * ACTIONS + rank[i]], occupied[x],
                                     occupied[rank[i]], draw[a * ACTIONS + x], draw[a * ACTIONS + rank[i]]) < 0) {
                rank[i + 1] = rank[i];
                i--;
            }
            rank[i + 1] = x;
        }
        int64_t used = 0;
        for (int j = 0; j < ACTIONS; j++) {
            const int action = rank[j];
            const int usable = action == STAY || (dist[a * ACTIONS + action] < unreachable && pref[a * ACTIONS + action] > 0);
            if (usable) s->candidates[a * ACTIONS + used++] = next[a * ACTIONS + action];
        }
        s->count[a] = used;  /* at least "stay" */
        firsts[a] = s->candidates[a * ACTIONS];
        s->target[a] = -1;
    }
    for (Py_ssize_t i = 0; i < n; i++)
        if (s->target[by[i]] < 0) decide(s, by[i]);
}

/* The scratch of a step of N agents on K cells (freed by release); 0 and a MemoryError when it fails. */
static int allocate(State *s, Py_ssize_t n, Py_ssize_t k) {
    s->n = n;
    s->k = k;
    s->candidates = (int64_t *)malloc(sizeof(int64_t) * (size_t)(n * ACTIONS + 1));
    s->count = (int64_t *)malloc(sizeof(int64_t) * (size_t)(n + 1));
    s->occupant = (int64_t *)malloc(sizeof(int64_t) * (size_t)(k + 1));
    s->reserved = (int64_t *)malloc(sizeof(int64_t) * (size_t)(k + 1));
    if (!s->candidates || !s->count || !s->occupant || !s->reserved) {
        PyErr_NoMemory();
        return 0;
    }
    return 1;
}

static void release(State *s) {
    free(s->candidates);
    free(s->count);
    free(s->occupant);
    free(s->reserved);
}

/* The checks both entry points make: every cell of ``here`` and every agent of ``by`` in range. */
static int check_order(const int64_t *here, const int64_t *by, Py_ssize_t n, Py_ssize_t k) {
    for (Py_ssize_t a = 0; a < n; a++)
        if (here[a] < 0 || here[a] >= k || by[a] < 0 || by[a] >= n) {
            PyErr_SetString(PyExc_IndexError, "a cell or an agent of the order is out of range");
            return 0;
        }
    return 1;
}

static PyObject *shield(PyObject *self, PyObject *args) {
    Py_buffer here, cells, distance, draws, preference, order, target, first;
    Py_ssize_t k;
    long long unreachable;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*nLw*w*", &here, &cells, &distance, &draws, &preference, &order, &k, &unreachable, &target, &first))
        return NULL;
    PyObject *result = NULL;
    State s = {0};
    const Py_ssize_t n = here.len / (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t wide = n * ACTIONS * (Py_ssize_t)sizeof(int64_t);
    if (here.len % (Py_ssize_t)sizeof(int64_t) != 0 || cells.len != wide || distance.len != wide || draws.len != wide || preference.len != wide ||
        order.len != here.len || target.len != here.len || first.len != here.len || k < 0) {
        PyErr_SetString(PyExc_ValueError, "buffer sizes disagree: here, order, target and first N int64; cells and distance N*5 int64; draws and preference N*5 float64");
        goto done;
    }
    s.here = (const int64_t *)here.buf;
    const int64_t *next = (const int64_t *)cells.buf, *by = (const int64_t *)order.buf;
    if (!check_order(s.here, by, n, k)) goto done;
    for (Py_ssize_t i = 0; i < n * ACTIONS; i++)
        if (next[i] < 0 || next[i] > k) {
            PyErr_SetString(PyExc_IndexError, "a next cell is out of range (K marks a blocked one)");
            goto done;
        }
    if (!allocate(&s, n, k)) goto done;
    s.target = (int64_t *)target.buf;
    run(&s, next, (const int64_t *)distance.buf, (const double *)draws.buf, (const double *)preference.buf, by, unreachable, (int64_t *)first.buf);
    result = Py_None;
    Py_INCREF(result);
done:
    release(&s);
    PyBuffer_Release(&here);
    PyBuffer_Release(&cells);
    PyBuffer_Release(&distance);
    PyBuffer_Release(&draws);
    PyBuffer_Release(&preference);
    PyBuffer_Release(&order);
    PyBuffer_Release(&target);
    PyBuffer_Release(&first);
    return result;
}

static const int64_t DELTA[ACTIONS][2] = {{0, 0}, {-1, 0}, {1, 0}, {0, -1}, {0, 1}}; /* rules.ACTION_DELTAS */

/* The action of agent a whose next cells are next[a*5 ...] that leads into ``cell`` (one of them). */
static int64_t action_into(const int64_t *next, Py_ssize_t a, int64_t cell) {
    for (int j = 0; j < ACTIONS; j++)
        if (next[a * ACTIONS + j] == cell) return j;
    return STAY;
}

static PyObject *shield_on_fields(PyObject *self, PyObject *args) {
    Py_buffer positions, pool, offsets, index, draws, preference, order, actions, first;
    Py_ssize_t width, border, index_width, k;
    long long unreachable;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*nny*ny*y*y*nLw*w*", &positions, &pool, &offsets, &width, &border, &index, &index_width, &draws, &preference,
                          &order, &k, &unreachable, &actions, &first))
        return NULL;
    PyObject *result = NULL;
    State s = {0};
    int64_t *here = NULL, *next = NULL, *dist = NULL, *target = NULL;
    const Py_ssize_t n = order.len / (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t wide = n * ACTIONS * (Py_ssize_t)sizeof(double);
    const Py_ssize_t pool_cells = pool.len / (Py_ssize_t)sizeof(int32_t), index_cells = index.len / (Py_ssize_t)sizeof(int64_t);
    if (order.len % (Py_ssize_t)sizeof(int64_t) != 0 || positions.len != 2 * order.len || offsets.len != order.len || draws.len != wide ||
        preference.len != wide || actions.len != order.len || first.len != order.len || k < 0 || width < 3 || border < 1 || index_width < 3 ||
        index_cells % index_width != 0) {
        PyErr_SetString(PyExc_ValueError, "buffer sizes disagree: order, offsets, actions and first N int64; positions N*2 int64; draws and preference N*5 float64; border >= 1");
        goto done;
    }
    const int64_t *at = (const int64_t *)positions.buf, *offset = (const int64_t *)offsets.buf, *cell_id = (const int64_t *)index.buf;
    const int32_t *field = (const int32_t *)pool.buf;
    const Py_ssize_t index_height = index_cells / index_width;
    here = (int64_t *)malloc(sizeof(int64_t) * (size_t)(n + 1));
    target = (int64_t *)malloc(sizeof(int64_t) * (size_t)(n + 1));
    next = (int64_t *)malloc(sizeof(int64_t) * (size_t)(n * ACTIONS + 1));
    dist = (int64_t *)malloc(sizeof(int64_t) * (size_t)(n * ACTIONS + 1));
    if (!here || !target || !next || !dist) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t a = 0; a < n; a++) {
        const int64_t row = at[2 * a], col = at[2 * a + 1];
        /* the agent's cell inside the map: its four neighbours lie inside the index's border of one */
        if (row < 0 || col < 0 || row + 2 >= index_height || col + 2 >= index_width) {
            PyErr_SetString(PyExc_IndexError, "an agent's cell is outside the map");
            goto done;
        }
        for (int j = 0; j < ACTIONS; j++) {
            const int64_t r = row + DELTA[j][0], c = col + DELTA[j][1];
            const int64_t flat = offset[a] + (r + border) * width + (c + border);
            if (flat < 0 || flat >= pool_cells) {
                PyErr_SetString(PyExc_IndexError, "a field read falls outside the pool");
                goto done;
            }
            next[a * ACTIONS + j] = cell_id[(r + 1) * index_width + (c + 1)];
            dist[a * ACTIONS + j] = field[flat];
            if (next[a * ACTIONS + j] < 0 || next[a * ACTIONS + j] > k) {
                PyErr_SetString(PyExc_IndexError, "a compact cell id is out of range");
                goto done;
            }
        }
        here[a] = next[a * ACTIONS + STAY];
    }
    const int64_t *by = (const int64_t *)order.buf;
    if (!check_order(here, by, n, k)) goto done;  /* an agent on a blocked cell reads K: out of range */
    if (!allocate(&s, n, k)) goto done;
    s.here = here;
    s.target = target;
    int64_t *firsts = (int64_t *)first.buf, *chosen = (int64_t *)actions.buf;
    run(&s, next, dist, (const double *)draws.buf, (const double *)preference.buf, by, unreachable, firsts);
    for (Py_ssize_t a = 0; a < n; a++) {
        chosen[a] = action_into(next, a, target[a]);
        firsts[a] = action_into(next, a, firsts[a]);
    }
    result = Py_None;
    Py_INCREF(result);
done:
    release(&s);
    free(here);
    free(target);
    free(next);
    free(dist);
    PyBuffer_Release(&positions);
    PyBuffer_Release(&pool);
    PyBuffer_Release(&offsets);
    PyBuffer_Release(&index);
    PyBuffer_Release(&draws);
    PyBuffer_Release(&preference);
    PyBuffer_Release(&order);
    PyBuffer_Release(&actions);
    PyBuffer_Release(&first);
    return result;
}

static PyMethodDef methods[] = {
    {"shield", shield, METH_VARARGS,
     "shield(here, cells, distance, draws, preference, order, num_cells, unreachable, target, first): one PIBT step without rotations."},
    {"shield_on_fields", shield_on_fields, METH_VARARGS,
     "shield_on_fields(positions, pool, offsets, width, border, index, index_width, draws, preference, order, num_cells, unreachable, actions, "
     "first): the same step reading the next cells and distances from whole fields."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_pibt", "Compiled collision shield (scrimp_runtime.planning.pibt).", -1, methods};

PyMODINIT_FUNC PyInit__pibt(void) { return PyModule_Create(&module); }
