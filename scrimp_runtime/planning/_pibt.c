/* Compiled PIBT steps: the collision shield of scrimp_runtime.planning.pibt and the successor of the
 * real-time LaCAM of scrimp_runtime.planning.lookahead (an optional extension: without a C compiler the
 * Python forms are used, with the same results; tests compare the two).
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
 *
 * lacam_successor(here, candidates, goals, order, fields, neighbours, occupant, reserved, target) -> bool
 *     The successor RealTimeLaCAM._generate makes once the low-level constraints are in ``target``: one
 *     joint_move without rotations, with LaCAM*'s swap rule (pibt.SwapRule) when ``fields`` is not
 *     empty, then _generate's checks. N agents on the distinct compact cells ``here`` (int64 N) of a
 *     graph of K cells whose neighbours ``neighbours`` (int64 K*4, up, down, left, right, K where none)
 *     are FreeCellGraph.neighbours; each agent's ranked candidates ``candidates`` (int64 N*5, the lists
 *     of CandidateOrder.rank, -1 after the last), its goal cell ``goals`` (int64 N); the decision order
 *     ``order`` (int64 N); ``fields`` (int32 N*K: agent a's BFS distance to its goal at cell c is
 *     fields[a*K + c]), or empty for no swap rule. ``target`` (int64 N) comes with the fixed cells (the
 *     constraints, -1 elsewhere) and leaves with every agent's next cell. ``occupant`` and ``reserved``
 *     (int64 K+1) are scratch kept by the caller between calls: ``occupant`` must be all -1 and is left so
 *     (it holds the agent on each cell during the call), ``reserved`` may hold anything. Returns False
 *     when two agents end on one cell or some agents swap or rotate (_has_cycle), True otherwise.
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
    int swap;                  /* whether the swap rule runs */
    const int32_t *field;      /* N*K, the swap rule's distances (NULL: read from the pool below) */
    const int32_t *pool;       /* or whole fields, as shield_on_fields reads them: agent a's from offsets[a] on, row-major */
    const int64_t *offsets, *cell_rc;  /* N; K*2, each compact cell's (row, col) */
    Py_ssize_t width, border;
    const int64_t *neighbours; /* K*4, K where none (read by the swap rule only) */
    const int64_t *goal;       /* N, each agent's goal cell (the swap rule only) */
    const unsigned char *eligible;  /* N, the agents that may start a swap (NULL: all) */
    int follows;               /* a partner must have the cell it follows into among its candidates (SwapRule.candidates) */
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

/* LaCAM*'s swap rule, as pibt.SwapRule: distance of ``agent`` to its goal at ``cell`` (SwapRule.d) */
static int32_t dist_at(const State *s, int64_t agent, int64_t cell) {
    if (s->field != NULL) return s->field[agent * s->k + cell];
    return s->pool[s->offsets[agent] + (s->cell_rc[2 * cell] + s->border) * s->width + (s->cell_rc[2 * cell + 1] + s->border)];
}

/* SwapRule._follows: ``cell`` is among agent ``other``'s candidates (always, without that check) */
static int follows(const State *s, int64_t other, int64_t cell) {
    if (!s->follows) return 1;
    for (int64_t c = 0; c < s->count[other]; c++)
        if (s->candidates[other * ACTIONS + c] == cell) return 1;
    return 0;
}

/* The j-th neighbour of ``cell``, -1 where none (K, or anything outside the graph) */
static int64_t neighbour(const State *s, int64_t cell, int j) {
    const int64_t v = s->neighbours[cell * 4 + j];
    return v >= 0 && v < s->k ? v : -1;
}

static int degree(const State *s, int64_t cell) {
    int count = 0;
    for (int j = 0; j < 4; j++) count += neighbour(s, cell, j) >= 0;
    return count;
}

/* A way on: not back to ``pusher``, and not a dead end held by an agent resting on its goal there. */
static int passable(const State *s, int64_t cell, int64_t pusher) {
    const int64_t holder = s->occupant[cell];
    return cell != pusher && !(degree(s, cell) == 1 && holder >= 0 && s->goal[holder] == cell);
}

static int room(const State *s, int64_t puller, int64_t pusher) {
    int count = 0;
    for (int j = 0; j < 4; j++) {
        const int64_t cell = neighbour(s, puller, j);
        count += cell >= 0 && passable(s, cell, pusher);
    }
    return count;
}

/* The first passable neighbour of ``puller`` (called where room() is 1). */
static int64_t next_on(const State *s, int64_t puller, int64_t pusher) {
    for (int j = 0; j < 4; j++) {
        const int64_t cell = neighbour(s, puller, j);
        if (cell >= 0 && passable(s, cell, pusher)) return cell;
    }
    return -1;
}

static int required(const State *s, int64_t pusher_agent, int64_t puller_agent, int64_t pusher, int64_t puller) {
    for (Py_ssize_t step = 0; step <= s->k; step++) {  /* len(occupant) = K + 1 rounds, as SwapRule._required */
        if (!(dist_at(s, pusher_agent, puller) < dist_at(s, pusher_agent, pusher))) break;
        const int free_ways = room(s, puller, pusher);
        if (free_ways >= 2) return 0; /* there is room to pass */
        if (free_ways <= 0) break;
        const int64_t ahead = next_on(s, puller, pusher);
        pusher = puller;
        puller = ahead;
    }
    return dist_at(s, puller_agent, pusher) < dist_at(s, puller_agent, puller) &&
           (dist_at(s, pusher_agent, pusher) == 0 || dist_at(s, pusher_agent, puller) < dist_at(s, pusher_agent, pusher));
}

static int possible(const State *s, int64_t pusher, int64_t puller) {
    const int64_t origin = pusher;
    for (Py_ssize_t step = 0; step <= s->k; step++) {
        if (puller == origin) return 0;
        const int free_ways = room(s, puller, pusher);
        if (free_ways >= 2) return 1;
        if (free_ways <= 0) return 0;
        const int64_t ahead = next_on(s, puller, pusher);
        pusher = puller;
        puller = ahead;
    }
    return 0;
}

/* SwapRule.partner: the agent ``agent`` must back off with, or -1. */
static int64_t partner_of(const State *s, int64_t agent, int64_t best) {
    if (s->eligible != NULL && !s->eligible[agent]) return -1;
    const int64_t mine = s->here[agent];
    int64_t other = s->occupant[best];
    if (other >= 0 && other != agent && s->target[other] < 0 && follows(s, other, mine) && required(s, agent, other, mine, s->here[other]) &&
        possible(s, s->here[other], mine))
        return other;
    for (int j = 0; j < 4; j++) { /* a neighbour that must pass the other way: clear the way */
        const int64_t cell = neighbour(s, mine, j);
        if (cell < 0) continue;
        other = s->occupant[cell];
        if (other < 0 || other == agent || best == cell || !follows(s, other, mine)) continue;
        if (required(s, other, agent, mine, best) && possible(s, best, mine)) return other;
    }
    return -1;
}

/* _decide: with a partner (the swap rule) the agent takes its candidates in reverse and the partner follows into its cell */
static int decide(State *s, int64_t agent) {
    const int64_t mine = s->here[agent], count = s->count[agent];
    const int64_t *ranked = s->candidates + agent * ACTIONS;
    const int64_t partner = s->swap && count > 0 ? partner_of(s, agent, ranked[0]) : -1;
    for (int64_t c = 0; c < count; c++) {
        const int64_t cell = partner >= 0 ? ranked[count - 1 - c] : ranked[c];
        if (s->reserved[cell] >= 0) continue;
        const int64_t other = s->occupant[cell];
        if (other >= 0 && other != agent && closes_cycle(s, agent, other)) continue;
        s->reserved[cell] = agent;
        s->target[agent] = cell;
        if (other >= 0 && other != agent && s->target[other] < 0 && !decide(s, other)) continue;
        if (partner >= 0 && s->target[partner] < 0 && s->reserved[mine] < 0 && cell != mine) {
            s->reserved[mine] = partner;
            s->target[partner] = mine;
        }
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
    Py_buffer neighbours = {0}, goals = {0}, cell_rc = {0}, eligible = {0};
    Py_ssize_t width, border, index_width, k;
    long long unreachable;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*nny*ny*y*y*nLw*w*|y*y*y*y*", &positions, &pool, &offsets, &width, &border, &index, &index_width, &draws,
                          &preference, &order, &k, &unreachable, &actions, &first, &neighbours, &goals, &cell_rc, &eligible))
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
    const int swap = neighbours.buf != NULL && neighbours.len > 0;
    if (swap && (neighbours.len != k * 4 * (Py_ssize_t)sizeof(int64_t) || goals.len != order.len || cell_rc.len != k * 2 * (Py_ssize_t)sizeof(int64_t) ||
                 eligible.len != n)) {
        PyErr_SetString(PyExc_ValueError, "swap buffer sizes disagree: neighbours K*4 int64, goals N int64, cells K*2 int64, eligible N bytes");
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
    if (swap) {  /* the swap rule reads each agent's field from the pool at compact cells (in the map: inside the pool) */
        const int64_t *rc = (const int64_t *)cell_rc.buf, *goal = (const int64_t *)goals.buf, *adjacent = (const int64_t *)neighbours.buf;
        for (Py_ssize_t c = 0; c < k; c++) {
            const int64_t row = rc[2 * c], col = rc[2 * c + 1];
            if (row < 0 || col < 0 || row + 2 >= index_height || col + 2 >= index_width) {
                PyErr_SetString(PyExc_IndexError, "a compact cell is outside the map");
                goto done;
            }
            for (int j = 0; j < 4; j++)
                if (adjacent[c * 4 + j] < 0 || adjacent[c * 4 + j] > k) {
                    PyErr_SetString(PyExc_IndexError, "a neighbour is out of range (K marks none)");
                    goto done;
                }
        }
        for (Py_ssize_t a = 0; a < n; a++) {
            if (goal[a] < 0 || goal[a] >= k) {
                PyErr_SetString(PyExc_IndexError, "a goal cell is out of range");
                goto done;
            }
            const int64_t last = offset[a] + (index_height - 3 + border) * width + (index_width - 3 + border);  /* the map's last cell */
            if (offset[a] < 0 || last >= pool_cells) {
                PyErr_SetString(PyExc_IndexError, "a field falls outside the pool");
                goto done;
            }
        }
        s.swap = 1;
        s.follows = 1;
        s.pool = field;
        s.offsets = offset;
        s.cell_rc = rc;
        s.width = width;
        s.border = border;
        s.neighbours = adjacent;
        s.goal = goal;
        s.eligible = (const unsigned char *)eligible.buf;
    }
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
    if (neighbours.buf != NULL) PyBuffer_Release(&neighbours);
    if (goals.buf != NULL) PyBuffer_Release(&goals);
    if (cell_rc.buf != NULL) PyBuffer_Release(&cell_rc);
    if (eligible.buf != NULL) PyBuffer_Release(&eligible);
    return result;
}

/* _has_cycle: does some agent move into a cell whose chain of moving occupants leads back to it (a swap, a
 * rotation)? ``state`` and ``chain`` are N scratch. */
static int has_cycle(const State *s, signed char *state, int64_t *chain) {
    for (Py_ssize_t a = 0; a < s->n; a++) state[a] = 0; /* 0 not seen, 1 on the chain being walked, 2 done */
    for (Py_ssize_t start = 0; start < s->n; start++) {
        int64_t agent = start;
        Py_ssize_t length = 0;
        while (state[agent] == 0 && s->target[agent] != s->here[agent]) {
            state[agent] = 1;
            chain[length++] = agent;
            const int64_t ahead = s->occupant[s->target[agent]];
            if (ahead < 0) break;
            if (state[ahead] == 1) return 1;
            agent = ahead;
        }
        for (Py_ssize_t i = 0; i < length; i++) state[chain[i]] = 2;
    }
    return 0;
}

static PyObject *lacam_successor(PyObject *self, PyObject *args) {
    Py_buffer here, candidates, goals, order, fields, neighbours, occupant, reserved, target;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*w*w*w*", &here, &candidates, &goals, &order, &fields, &neighbours, &occupant, &reserved, &target))
        return NULL;
    PyObject *result = NULL;
    State s = {0};
    signed char *state = NULL;
    int64_t *chain = NULL;
    const Py_ssize_t word = (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t n = here.len / word, k = neighbours.len / (4 * word);
    if (here.len % word != 0 || neighbours.len % (4 * word) != 0 || candidates.len != n * ACTIONS * word || goals.len != here.len ||
        order.len != here.len || target.len != here.len || occupant.len != (k + 1) * word || reserved.len != occupant.len ||
        (fields.len != 0 && fields.len != n * k * (Py_ssize_t)sizeof(int32_t))) {
        PyErr_SetString(PyExc_ValueError, "buffer sizes disagree: here, goals, order and target N int64; candidates N*5 int64; neighbours K*4 int64; "
                                          "occupant and reserved K+1 int64; fields N*K int32 or empty");
        goto done;
    }
    s.n = n;
    s.k = k;
    s.here = (const int64_t *)here.buf;
    s.candidates = (int64_t *)candidates.buf;
    s.target = (int64_t *)target.buf;
    s.occupant = (int64_t *)occupant.buf;
    s.reserved = (int64_t *)reserved.buf;
    s.field = fields.len != 0 ? (const int32_t *)fields.buf : NULL;
    s.swap = s.field != NULL;
    s.neighbours = (const int64_t *)neighbours.buf;
    s.goal = (const int64_t *)goals.buf;
    const int64_t *by = (const int64_t *)order.buf;
    if (!check_order(s.here, by, n, k)) goto done;
    s.count = (int64_t *)malloc(sizeof(int64_t) * (size_t)(n + 1));
    chain = (int64_t *)malloc(sizeof(int64_t) * (size_t)(n + 1));
    state = (signed char *)malloc((size_t)(n + 1));
    if (!s.count || !chain || !state) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t a = 0; a < n; a++) {
        s.count[a] = ACTIONS;
        for (int c = ACTIONS - 1; c >= 0; c--) {
            const int64_t cell = s.candidates[a * ACTIONS + c];
            if (cell < -1 || cell >= k) {
                PyErr_SetString(PyExc_IndexError, "a candidate cell is out of range (-1 after the last)");
                goto done;
            }
            if (cell < 0) s.count[a] = c;
        }
        if (s.target[a] < -1 || s.target[a] >= k) {
            PyErr_SetString(PyExc_IndexError, "a fixed target is out of range");
            goto done;
        }
        state[a] = 0;
    }
    for (Py_ssize_t a = 0; a < n; a++) { /* the order must be a permutation, the cells distinct (reserved marks them) */
        if (state[by[a]]++) {
            PyErr_SetString(PyExc_ValueError, "the order repeats an agent");
            goto done;
        }
        s.reserved[s.here[a]] = -1;
    }
    for (Py_ssize_t a = 0; a < n; a++) {
        if (s.reserved[s.here[a]] >= 0) {
            PyErr_SetString(PyExc_ValueError, "two agents stand on one cell");
            goto done;
        }
        s.reserved[s.here[a]] = a;
    }
    /* the step reads ``reserved`` only at these cells: clear them, then reserve the fixed targets (joint_move) */
    for (Py_ssize_t a = 0; a < n; a++) {
        s.reserved[s.here[a]] = -1;
        for (int64_t c = 0; c < s.count[a]; c++) s.reserved[s.candidates[a * ACTIONS + c]] = -1;
        if (s.target[a] >= 0) s.reserved[s.target[a]] = -1;
    }
    for (Py_ssize_t a = 0; a < n; a++)
        if (s.target[a] >= 0) s.reserved[s.target[a]] = a;
    for (Py_ssize_t a = 0; a < n; a++) s.occupant[s.here[a]] = a;
    for (Py_ssize_t i = 0; i < n; i++)
        if (s.target[by[i]] < 0) decide(&s, by[i]);
    /* _generate's checks: no two agents on one cell (reserved marks the targets), no swap or rotation */
    int valid = 1;
    for (Py_ssize_t a = 0; a < n; a++) s.reserved[s.target[a]] = -1;
    for (Py_ssize_t a = 0; a < n; a++) {
        if (s.reserved[s.target[a]] >= 0) valid = 0;
        s.reserved[s.target[a]] = a;
    }
    if (valid && has_cycle(&s, state, chain)) valid = 0;
    for (Py_ssize_t a = 0; a < n; a++) s.occupant[s.here[a]] = -1; /* left all -1, as it came */
    result = PyBool_FromLong(valid);
done:
    free(s.count);
    free(chain);
    free(state);
    PyBuffer_Release(&here);
    PyBuffer_Release(&candidates);
    PyBuffer_Release(&goals);
    PyBuffer_Release(&order);
    PyBuffer_Release(&fields);
    PyBuffer_Release(&neighbours);
    PyBuffer_Release(&occupant);
    PyBuffer_Release(&reserved);
    PyBuffer_Release(&target);
    return result;
}

static PyMethodDef methods[] = {
    {"shield", shield, METH_VARARGS,
     "shield(here, cells, distance, draws, preference, order, num_cells, unreachable, target, first): one PIBT step without rotations."},
    {"shield_on_fields", shield_on_fields, METH_VARARGS,
     "shield_on_fields(positions, pool, offsets, width, border, index, index_width, draws, preference, order, num_cells, unreachable, actions, "
     "first): the same step reading the next cells and distances from whole fields."},
    {"lacam_successor", lacam_successor, METH_VARARGS,
     "lacam_successor(here, candidates, goals, order, fields, neighbours, occupant, reserved, target): RealTimeLaCAM's successor (PIBT with the "
     "swap rule, then its checks); False when it fails them."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_pibt", "Compiled PIBT steps: the collision shield (scrimp_runtime.planning.pibt) and the lookahead's successor.", -1, methods};

PyMODINIT_FUNC PyInit__pibt(void) { return PyModule_Create(&module); }
