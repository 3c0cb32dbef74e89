/* Compiled distance searches of scrimp_runtime.world.distance (an optional extension: without a C
 * compiler the numpy forms are used, with the same results).
 *
 * fields(blocked, width, sources, out)
 *     BFS distance fields over a row-major grid whose outermost ring is blocked: ``blocked`` a
 *     bytes-like of H*W flags (non-zero: blocked), ``sources`` an int64 buffer of G flat free cells,
 *     ``out`` a writable int32 buffer of G*H*W receiving the moves from every cell to each source
 *     (INT32_MAX on blocked and cut-off cells).
 *
 * search(blocked, tiles_wide, goal, anchors, margin, dist, stamp, generation) -> (complete, tiles)
 *     Distances to ``goal`` over a map stored in 32x32 tiles (tile-major, row-major inside each
 *     tile, a border of whole blocked tiles): an A* from the goal towards the cells ``anchors`` (int64
 *     buffer of cells in the same layout) whose heuristic is the Manhattan distance to their bounding
 *     box, with integer f in buckets (f grows by 0, 1 or 2 per move). Every cell it closes has its exact
 *     distance, and it closes every cell whose distance plus heuristic is at most F + ``margin``,
 *     where F is the f at which the last anchor was closed: the anchors, the cells around them, and
 *     the cells about a shortest path from them to the goal. With no anchors it is a full BFS.
 *     ``dist`` (int32) and ``stamp`` (uint32), one entry per cell, are the caller's scratch, reused
 *     between calls without clearing: a cell was reached in this call when its stamp is
 *     ``generation`` and closed when it is ``generation + 1`` (the caller steps generation by 2).
 *     Returns whether the search ran out of cells (then every cell not reached is cut off from the
 *     goal) and the tiles it reached, as int32 bytes. Runs without the GIL.
 *
 * avoiding(neighbours, heuristic, start, blocked, bound, best, stamp, generation) -> int or None
 *     The shortest path length from the compact free cell ``start`` to a goal with the cell ``blocked``
 *     removed, or None when it is longer than ``bound`` or cut off: an A* over a free-cell graph of K
 *     cells (``neighbours`` int64 K*4, the sentinel K for a missing neighbour) whose heuristic is the
 *     goal's exact distance field without the block (``heuristic`` int32 K, INT32_MAX where the goal
 *     cannot be reached), so f grows by 0 or 2 per move and three buckets of f hold the open cells.
 *     ``best`` (int32) and ``stamp`` (uint32), K entries each, are the caller's scratch as in search.
 *     Keeps the GIL: it is short, and the caller's scratch is then never shared by two calls at once.
 *
 * avoiding_many(neighbours, heuristics, which, starts, blocked, bounds, best, stamp, generation, out)
 *     avoiding for P pairs in one call: pair p searches from ``starts[p]`` with ``blocked[p]`` removed,
 *     bounded at ``bounds[p]``, with the field ``heuristics[which[p]]`` (a sequence of int32 K
 *     buffers), and writes its length, or -1, into ``out[p]`` (``which``, ``starts``, ``blocked``,
 *     ``bounds`` and ``out`` int64 P buffers; a start of K, off the graph, or on its blocked cell gives
 *     -1). Pair p uses the generations ``generation + 2p`` and one more. Keeps the GIL, like avoiding.
 *
 * blocking(pool, width, cells, offsets, walkers, blockers, threshold, counts)
 *     rewards.blocking_counts on whole fields: each walker's goal field is the ``cells`` int32 values
 *     of ``pool`` from ``offsets[w]`` on (a row-major grid ``width`` wide with a blocked outer ring,
 *     INT32_MAX where the goal cannot be reached); ``walkers`` (W int64) and ``blockers`` (B int64)
 *     are cells of that grid. Writes into ``counts[b]`` (B int64) how many walkers blocker b blocks:
 *     those whose goal it sits on, and those for which it lies on a shortest path (Manhattan distance
 *     to it plus its distance to the goal at most the walker's own) and removing its cell leaves no
 *     path within the walker's distance plus ``threshold`` (the grid form of avoiding's A*). Walkers
 *     already cut off count for no one. Keeps the GIL; its scratch is its own.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

static PyObject *fields(PyObject *self, PyObject *args) {
    Py_buffer blocked, sources, out;
    Py_ssize_t width;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*ny*w*", &blocked, &width, &sources, &out)) return NULL;
    PyObject *result = NULL;
    const Py_ssize_t cells = blocked.len;
    const Py_ssize_t count = sources.len / (Py_ssize_t)sizeof(int64_t);
    if (width < 3 || cells % width != 0 || cells / width < 3 || cells > INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "blocked must be a bordered grid of at least 3x3 cells and width must divide its size");
        goto done;
    }
    if (sources.len % (Py_ssize_t)sizeof(int64_t) != 0 || out.len != count * cells * (Py_ssize_t)sizeof(int32_t)) {
        PyErr_SetString(PyExc_ValueError, "sources must hold int64 cells and out G*H*W int32 values");
        goto done;
    }
    const uint8_t *wall = (const uint8_t *)blocked.buf;
    const int64_t *source = (const int64_t *)sources.buf;
    for (Py_ssize_t g = 0; g < count; g++) {
        if (source[g] < 0 || source[g] >= cells || wall[source[g]]) {
            PyErr_Format(PyExc_ValueError, "source %zd (flat cell %lld) is blocked or outside the grid", g, (long long)source[g]);
            goto done;
        }
    }
    int32_t *queue = PyMem_RawMalloc((size_t)cells * sizeof(int32_t));
    if (queue == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    const int32_t step[4] = {(int32_t)-width, (int32_t)width, -1, 1};
    for (Py_ssize_t g = 0; g < count; g++) {
        int32_t *dist = (int32_t *)out.buf + g * cells;
        /* -1 marks blocked cells while the search runs, so one read tells "new" from "blocked or seen" */
        for (Py_ssize_t i = 0; i < cells; i++) dist[i] = wall[i] ? -1 : INT32_MAX;
        Py_ssize_t head = 0, tail = 0;
        dist[source[g]] = 0;
        queue[tail++] = (int32_t)source[g];
        while (head < tail) {
            const int32_t cell = queue[head++];
            const int32_t next = dist[cell] + 1;
            for (int k = 0; k < 4; k++) {
                const int32_t n = cell + step[k];
                if (dist[n] == INT32_MAX) {
                    dist[n] = next;
                    queue[tail++] = n;
                }
            }
        }
        for (Py_ssize_t i = 0; i < cells; i++) dist[i] = dist[i] < 0 ? INT32_MAX : dist[i];
    }
    Py_END_ALLOW_THREADS
    PyMem_RawFree(queue);
    result = Py_None;
    Py_INCREF(result);
done:
    PyBuffer_Release(&blocked);
    PyBuffer_Release(&sources);
    PyBuffer_Release(&out);
    return result;
}

/* A growable stack of int32 cells: one bucket of equal f. */
typedef struct {
    int32_t *items;
    Py_ssize_t size, room;
} Stack;

static int push(Stack *s, int32_t cell) {
    if (s->size == s->room) {
        Py_ssize_t room = s->room ? 2 * s->room : 1024;
        int32_t *grown = PyMem_RawRealloc(s->items, (size_t)room * sizeof(int32_t));
        if (grown == NULL) return -1;
        s->items = grown;
        s->room = room;
    }
    s->items[s->size++] = cell;
    return 0;
}

static PyObject *search(PyObject *self, PyObject *args) {
    Py_buffer blocked, anchors, dist_buffer, stamp_buffer;
    Py_ssize_t tiles_wide, goal, margin;
    unsigned long generation;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*nny*nw*w*k", &blocked, &tiles_wide, &goal, &anchors, &margin, &dist_buffer, &stamp_buffer,
                          &generation))
        return NULL;
    PyObject *result = NULL;
    const Py_ssize_t cells = blocked.len, row_of_tiles = tiles_wide * 1024;
    const Py_ssize_t count = anchors.len / (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t tiles = cells / 1024;
    const uint8_t *wall = (const uint8_t *)blocked.buf;
    const int64_t *anchor = (const int64_t *)anchors.buf;
    int32_t *dist = (int32_t *)dist_buffer.buf;
    uint32_t *stamp = (uint32_t *)stamp_buffer.buf;
    const uint32_t seen = (uint32_t)generation, closed = (uint32_t)generation + 1;
    Stack bucket[3] = {{0}}, reached = {0};
    uint8_t *tile_seen = NULL;
    if (tiles_wide < 3 || cells % row_of_tiles != 0 || cells / row_of_tiles < 3 || cells > INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "blocked must hold whole rows of 32x32 tiles, at least 3x3 tiles");
        goto done;
    }
    if (anchors.len % (Py_ssize_t)sizeof(int64_t) != 0 || dist_buffer.len != cells * (Py_ssize_t)sizeof(int32_t) ||
        stamp_buffer.len != cells * (Py_ssize_t)sizeof(uint32_t)) {
        PyErr_SetString(PyExc_ValueError, "anchors must hold int64 cells, dist and stamp one 4-byte entry per cell");
        goto done;
    }
    if (goal < 0 || goal >= cells || wall[goal] || margin < 0 || generation == 0 || generation >= UINT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "the goal must be a free cell, margin >= 0 and 0 < generation < 2**32 - 1");
        goto done;
    }
    int32_t top = INT32_MAX, bottom = -1, left = INT32_MAX, right = -1;
    for (Py_ssize_t a = 0; a < count; a++) {
        if (anchor[a] < 0 || anchor[a] >= cells || wall[anchor[a]]) {
            PyErr_Format(PyExc_ValueError, "anchor %zd (cell %lld) is blocked or outside the grid", a, (long long)anchor[a]);
            goto done;
        }
        const int32_t t = (int32_t)(anchor[a] >> 10), r = (t / (int32_t)tiles_wide) * 32 + (int32_t)((anchor[a] >> 5) & 31);
        const int32_t c = (t % (int32_t)tiles_wide) * 32 + (int32_t)(anchor[a] & 31);
        top = r < top ? r : top, bottom = r > bottom ? r : bottom, left = c < left ? c : left, right = c > right ? c : right;
    }
    tile_seen = PyMem_RawCalloc((size_t)tiles, 1);
    if (tile_seen == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    int failed = 0, complete = 1;
    Py_BEGIN_ALLOW_THREADS
    const int32_t down_tile = (int32_t)row_of_tiles - 31 * 32, up_tile = -down_tile;
#define HEURISTIC(cell, out)                                                                            \
    do {                                                                                               \
        const int32_t t_ = (cell) >> 10, r_ = (t_ / (int32_t)tiles_wide) * 32 + (((cell) >> 5) & 31);   \
        const int32_t c_ = (t_ % (int32_t)tiles_wide) * 32 + ((cell) & 31);                           \
        out = count == 0 ? 0 : (r_ < top ? top - r_ : r_ > bottom ? r_ - bottom : 0) + (c_ < left ? left - c_ : c_ > right ? c_ - right : 0); \
    } while (0)
    Py_ssize_t open_anchors = count;
    int64_t f = 0, stop = INT64_MAX;
    int32_t h0;
    HEURISTIC((int32_t)goal, h0);
    f = h0;
    dist[goal] = 0;
    stamp[goal] = seen;
    tile_seen[goal >> 10] = 1;
    failed |= push(&reached, (int32_t)(goal >> 10));
    failed |= push(&bucket[f % 3], (int32_t)goal);
    Py_ssize_t waiting = 1;
    while (!failed) {
        Stack *now = &bucket[f % 3];
        if (now->size == 0) {
            if (waiting == 0) break; /* ran out of cells: complete */
            if (++f > stop) {
                complete = 0;
                break;
            }
            continue;
        }
        const int32_t cell = now->items[--now->size];
        waiting--;
        if (stamp[cell] == closed) continue;
        stamp[cell] = closed;
        if (open_anchors > 0) {
            int32_t h;
            HEURISTIC(cell, h);
            if (h == 0) {
                for (Py_ssize_t a = 0; a < count; a++) open_anchors -= anchor[a] == cell;
                if (open_anchors == 0) stop = f + margin;
            }
        }
        const int32_t next = dist[cell] + 1;
        const int32_t r = (cell >> 5) & 31, c = cell & 31;
        const int32_t around[4] = {cell + (r ? -32 : up_tile), cell + (r < 31 ? 32 : down_tile), cell + (c ? -1 : 31 - 1024),
                                   cell + (c < 31 ? 1 : 1024 - 31)};
        for (int k = 0; k < 4; k++) {
            const int32_t n = around[k];
            if (wall[n] || stamp[n] == closed || (stamp[n] == seen && dist[n] <= next)) continue;
            if (stamp[n] != seen && !tile_seen[n >> 10]) {
                tile_seen[n >> 10] = 1;
                failed |= push(&reached, n >> 10);
            }
            stamp[n] = seen;
            dist[n] = next;
            int32_t h;
            HEURISTIC(n, h);
            failed |= push(&bucket[(next + h) % 3], n);
            waiting++;
        }
    }
#undef HEURISTIC
    Py_END_ALLOW_THREADS
    if (failed) {
        PyErr_NoMemory();
        goto done;
    }
    PyObject *touched = PyBytes_FromStringAndSize((const char *)reached.items, reached.size * (Py_ssize_t)sizeof(int32_t));
    if (touched != NULL) result = Py_BuildValue("(NN)", PyBool_FromLong(complete), touched);
done:
    for (int b = 0; b < 3; b++) PyMem_RawFree(bucket[b].items);
    PyMem_RawFree(reached.items);
    PyMem_RawFree(tile_seen);
    PyBuffer_Release(&blocked);
    PyBuffer_Release(&anchors);
    PyBuffer_Release(&dist_buffer);
    PyBuffer_Release(&stamp_buffer);
    return result;
}

/* One A* of avoiding: 0 with *length (-1: cut off or past bound), -1 out of memory, -2 when the
 * heuristic is not the goal's field. The buckets are the caller's, emptied here (their room is kept).
 * The cells are a free-cell graph (``neighbours`` K*4), or, with ``neighbours`` NULL, a row-major grid
 * ``width`` wide whose outer ring reads INT32_MAX in ``h`` (a cell's neighbours: -width, +width, -1, +1). */
static int avoid_one(const int64_t *neighbours, Py_ssize_t width, const int32_t *h, Py_ssize_t cells, Py_ssize_t start, Py_ssize_t blocked,
                     Py_ssize_t bound, int32_t *best, uint32_t *stamp, uint32_t generation, Stack bucket[3], long long *length) {
    const int64_t step[4] = {-(int64_t)width, (int64_t)width, -1, 1};
    const uint32_t seen = generation, closed = generation + 1;
    *length = -1;
    for (int b = 0; b < 3; b++) bucket[b].size = 0;
    if (start == blocked || h[start] == INT32_MAX || h[start] > bound) return 0;
    int64_t f = h[start];
    best[start] = 0;
    stamp[start] = seen;
    if (push(&bucket[f % 3], (int32_t)start)) return -1;
    Py_ssize_t waiting = 1;
    while (waiting > 0) {
        Stack *now = &bucket[f % 3];
        if (now->size == 0) {
            if (++f > bound) break;
            continue;
        }
        const int32_t cell = now->items[--now->size];
        waiting--;
        const int32_t g = (int32_t)(f - h[cell]);
        if (stamp[cell] == closed || best[cell] < g) continue; /* expanded already, or a stale entry */
        stamp[cell] = closed;
        if (h[cell] == 0) {
            *length = g;
            break;
        }
        for (int k = 0; k < 4; k++) {
            const int64_t n = neighbours ? neighbours[4 * (int64_t)cell + k] : cell + step[k];
            if (n < 0 || n >= cells || n == blocked || h[n] == INT32_MAX || stamp[n] == closed) continue;
            const int32_t next = g + 1;
            if (stamp[n] == seen && best[n] <= next) continue;
            const int64_t fn = (int64_t)next + h[n];
            if (fn < f || fn > f + 2) return -2;
            if (fn > bound) continue;
            stamp[n] = seen;
            best[n] = next;
            if (push(&bucket[fn % 3], (int32_t)n)) return -1;
            waiting++;
        }
    }
    return 0;
}

static int avoid_failed(int status) {
    if (status == -1) PyErr_NoMemory();
    else PyErr_SetString(PyExc_ValueError, "the heuristic is not the goal's distance field (f must grow by 0, 1 or 2 per move)");
    return -1;
}

static PyObject *avoiding(PyObject *self, PyObject *args) {
    Py_buffer neighbour_buffer, heuristic_buffer, best_buffer, stamp_buffer;
    Py_ssize_t start, blocked, bound;
    unsigned long generation;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*nnnw*w*k", &neighbour_buffer, &heuristic_buffer, &start, &blocked, &bound, &best_buffer,
                          &stamp_buffer, &generation))
        return NULL;
    PyObject *result = NULL;
    Stack bucket[3] = {{0}};
    const Py_ssize_t cells = heuristic_buffer.len / (Py_ssize_t)sizeof(int32_t);
    if (heuristic_buffer.len % (Py_ssize_t)sizeof(int32_t) != 0 || cells > INT32_MAX - 1 ||
        neighbour_buffer.len != cells * 4 * (Py_ssize_t)sizeof(int64_t) || best_buffer.len != cells * (Py_ssize_t)sizeof(int32_t) ||
        stamp_buffer.len != cells * (Py_ssize_t)sizeof(uint32_t)) {
        PyErr_SetString(PyExc_ValueError, "heuristic must hold K int32 values, neighbours K*4 int64, best and stamp K 4-byte entries");
        goto done;
    }
    if (start < 0 || start >= cells || blocked < 0 || blocked > cells || generation == 0 || generation >= UINT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "start must be a cell of the graph, blocked a cell or K (none), and 0 < generation < 2**32 - 1");
        goto done;
    }
    long long length;
    const int status = avoid_one((const int64_t *)neighbour_buffer.buf, 0, (const int32_t *)heuristic_buffer.buf, cells, start, blocked, bound,
                                 (int32_t *)best_buffer.buf, (uint32_t *)stamp_buffer.buf, (uint32_t)generation, bucket, &length);
    if (status != 0) {
        avoid_failed(status);
        goto done;
    }
    if (length >= 0) {
        result = PyLong_FromLongLong(length);
    } else {
        result = Py_None;
        Py_INCREF(result);
    }
done:
    for (int b = 0; b < 3; b++) PyMem_RawFree(bucket[b].items);
    PyBuffer_Release(&neighbour_buffer);
    PyBuffer_Release(&heuristic_buffer);
    PyBuffer_Release(&best_buffer);
    PyBuffer_Release(&stamp_buffer);
    return result;
}

static PyObject *avoiding_many(PyObject *self, PyObject *args) {
    Py_buffer neighbour_buffer, which_buffer, start_buffer, blocked_buffer, bound_buffer, best_buffer, stamp_buffer, out_buffer;
    PyObject *heuristics;
    unsigned long generation;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*Oy*y*y*y*w*w*kw*", &neighbour_buffer, &heuristics, &which_buffer, &start_buffer, &blocked_buffer, &bound_buffer,
                          &best_buffer, &stamp_buffer, &generation, &out_buffer))
        return NULL;
    PyObject *result = NULL;
    Stack bucket[3] = {{0}};
    Py_buffer *fields = NULL;
    Py_ssize_t held = 0;
    const Py_ssize_t cells = best_buffer.len / (Py_ssize_t)sizeof(int32_t);
    const Py_ssize_t pairs = which_buffer.len / (Py_ssize_t)sizeof(int64_t);
    PyObject *sequence = PySequence_Fast(heuristics, "heuristics must be a sequence of int32 fields");
    if (sequence == NULL) goto done;
    const Py_ssize_t count = PySequence_Fast_GET_SIZE(sequence);
    if (best_buffer.len % (Py_ssize_t)sizeof(int32_t) != 0 || cells > INT32_MAX - 1 || neighbour_buffer.len != cells * 4 * (Py_ssize_t)sizeof(int64_t) ||
        stamp_buffer.len != cells * (Py_ssize_t)sizeof(uint32_t) || which_buffer.len != pairs * (Py_ssize_t)sizeof(int64_t) ||
        start_buffer.len != which_buffer.len || blocked_buffer.len != which_buffer.len || bound_buffer.len != which_buffer.len ||
        out_buffer.len != which_buffer.len) {
        PyErr_SetString(PyExc_ValueError, "neighbours must hold K*4 int64, best and stamp K 4-byte entries, which/starts/blocked/bounds/out P int64 each");
        goto done;
    }
    if (generation == 0 || (unsigned long long)generation + 2 * (unsigned long long)pairs >= UINT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "0 < generation and generation + 2 * pairs < 2**32 - 1");
        goto done;
    }
    fields = PyMem_RawCalloc((size_t)(count ? count : 1), sizeof(Py_buffer));
    if (fields == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    for (; held < count; held++) {
        if (PyObject_GetBuffer(PySequence_Fast_GET_ITEM(sequence, held), &fields[held], PyBUF_SIMPLE) != 0) goto done;
        if (fields[held].len != cells * (Py_ssize_t)sizeof(int32_t)) {
            held++;
            PyErr_SetString(PyExc_ValueError, "every heuristic must hold K int32 values");
            goto done;
        }
    }
    const int64_t *which = (const int64_t *)which_buffer.buf, *starts = (const int64_t *)start_buffer.buf;
    const int64_t *blocks = (const int64_t *)blocked_buffer.buf, *bounds = (const int64_t *)bound_buffer.buf;
    int64_t *out = (int64_t *)out_buffer.buf;
    for (Py_ssize_t p = 0; p < pairs; p++) {
        if (which[p] < 0 || which[p] >= count || starts[p] < 0 || starts[p] > cells || blocks[p] < 0 || blocks[p] > cells) {
            PyErr_SetString(PyExc_ValueError, "which must index heuristics, starts and blocked be cells or K (none)");
            goto done;
        }
    }
    for (Py_ssize_t p = 0; p < pairs; p++) {
        out[p] = -1;
        if (starts[p] == cells || starts[p] == blocks[p]) continue; /* off the graph, or standing on the removed cell */
        long long length;
        const int status = avoid_one((const int64_t *)neighbour_buffer.buf, 0, (const int32_t *)fields[which[p]].buf, cells, starts[p], blocks[p],
                                     bounds[p], (int32_t *)best_buffer.buf, (uint32_t *)stamp_buffer.buf, (uint32_t)(generation + 2 * p), bucket, &length);
        if (status != 0) {
            avoid_failed(status);
            goto done;
        }
        out[p] = length;
    }
    result = Py_None;
    Py_INCREF(result);
done:
    for (int b = 0; b < 3; b++) PyMem_RawFree(bucket[b].items);
    for (Py_ssize_t k = 0; k < held; k++) PyBuffer_Release(&fields[k]);
    PyMem_RawFree(fields);
    Py_XDECREF(sequence);
    PyBuffer_Release(&neighbour_buffer);
    PyBuffer_Release(&which_buffer);
    PyBuffer_Release(&start_buffer);
    PyBuffer_Release(&blocked_buffer);
    PyBuffer_Release(&bound_buffer);
    PyBuffer_Release(&best_buffer);
    PyBuffer_Release(&stamp_buffer);
    PyBuffer_Release(&out_buffer);
    return result;
}

static PyObject *blocking(PyObject *self, PyObject *args) {
    Py_buffer pool_buffer, offset_buffer, walker_buffer, blocker_buffer, count_buffer;
    Py_ssize_t width, cells, threshold;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*nny*y*y*nw*", &pool_buffer, &width, &cells, &offset_buffer, &walker_buffer, &blocker_buffer, &threshold,
                          &count_buffer))
        return NULL;
    PyObject *result = NULL;
    Stack bucket[3] = {{0}};
    int32_t *best = NULL;
    uint32_t *stamp = NULL;
    const Py_ssize_t walkers = offset_buffer.len / (Py_ssize_t)sizeof(int64_t), blockers = count_buffer.len / (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t pool_cells = pool_buffer.len / (Py_ssize_t)sizeof(int32_t);
    if (offset_buffer.len % (Py_ssize_t)sizeof(int64_t) != 0 || count_buffer.len % (Py_ssize_t)sizeof(int64_t) != 0 ||
        walker_buffer.len != offset_buffer.len || blocker_buffer.len != count_buffer.len || width < 3 || cells < 3 * width ||
        cells % width != 0 || cells > INT32_MAX - 1 || threshold < 0 || threshold > INT32_MAX / 2) {
        PyErr_SetString(PyExc_ValueError,
                        "offsets and walkers must hold W int64, blockers and counts B int64, the field a bordered grid of cells = H*W, 0 <= threshold");
        goto done;
    }
    const int32_t *pool = (const int32_t *)pool_buffer.buf;
    const int64_t *offsets = (const int64_t *)offset_buffer.buf, *walker = (const int64_t *)walker_buffer.buf;
    const int64_t *blocker = (const int64_t *)blocker_buffer.buf;
    int64_t *counts = (int64_t *)count_buffer.buf;
    for (Py_ssize_t w = 0; w < walkers; w++)
        if (offsets[w] < 0 || offsets[w] > pool_cells - cells || walker[w] < 0 || walker[w] >= cells) {
            PyErr_SetString(PyExc_IndexError, "a field offset or a walker's cell is outside the pool");
            goto done;
        }
    for (Py_ssize_t b = 0; b < blockers; b++)
        if (blocker[b] < 0 || blocker[b] >= cells) {
            PyErr_SetString(PyExc_IndexError, "a blocker's cell is outside the field");
            goto done;
        }
    best = PyMem_RawMalloc((size_t)cells * sizeof(int32_t));
    stamp = PyMem_RawCalloc((size_t)cells, sizeof(uint32_t));
    if (best == NULL || stamp == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    uint32_t generation = 1;
    for (Py_ssize_t b = 0; b < blockers; b++) {
        counts[b] = 0;
        const int64_t rb = blocker[b] / width, cb = blocker[b] % width;
        for (Py_ssize_t w = 0; w < walkers; w++) {
            const int32_t *h = pool + offsets[w];
            const int32_t own = h[walker[w]], at = h[blocker[b]];
            if (own == INT32_MAX || at == INT32_MAX) continue; /* the walker is cut off already, or the blocker's cell is */
            const int64_t rw = walker[w] / width, cw = walker[w] % width;
            const int64_t manhattan = (rb > rw ? rb - rw : rw - rb) + (cb > cw ? cb - cw : cw - cb);
            if (manhattan + at > own) continue; /* the blocker's cell is on no shortest path of the walker */
            if (at == 0) { /* it sits on the walker's goal: cut off */
                counts[b]++;
                continue;
            }
            if (generation >= UINT32_MAX - 2) { /* (a search takes two generations) */
                memset(stamp, 0, (size_t)cells * sizeof(uint32_t));
                generation = 1;
            }
            long long length;
            const int status = avoid_one(NULL, width, h, cells, walker[w], blocker[b], (Py_ssize_t)own + threshold, best, stamp, generation, bucket,
                                         &length);
            generation += 2;
            if (status != 0) {
                avoid_failed(status);
                goto done;
            }
            counts[b] += length < 0;
        }
    }
    result = Py_None;
    Py_INCREF(result);
done:
    for (int b = 0; b < 3; b++) PyMem_RawFree(bucket[b].items);
    PyMem_RawFree(best);
    PyMem_RawFree(stamp);
    PyBuffer_Release(&pool_buffer);
    PyBuffer_Release(&offset_buffer);
    PyBuffer_Release(&walker_buffer);
    PyBuffer_Release(&blocker_buffer);
    PyBuffer_Release(&count_buffer);
    return result;
}

static PyMethodDef methods[] = {
    {"fields", fields, METH_VARARGS, "fields(blocked, width, sources, out): BFS distance fields, one per source, into out."},
    {"search", search, METH_VARARGS, "search(blocked, tiles_wide, goal, anchors, margin, dist, stamp, generation) -> (complete, tiles)."},
    {"avoiding", avoiding, METH_VARARGS,
     "avoiding(neighbours, heuristic, start, blocked, bound, best, stamp, generation) -> shortest length avoiding blocked, or None."},
    {"avoiding_many", avoiding_many, METH_VARARGS,
     "avoiding_many(neighbours, heuristics, which, starts, blocked, bounds, best, stamp, generation, out): avoiding for P pairs into out."},
    {"blocking", blocking, METH_VARARGS,
     "blocking(pool, width, cells, offsets, walkers, blockers, threshold, counts): how many walkers each blocker blocks, on whole fields."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_bfs", "Compiled distance searches.", -1, methods};

PyMODINIT_FUNC PyInit__bfs(void) { return PyModule_Create(&module); }
