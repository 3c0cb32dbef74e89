/* Compiled observation channels of scrimp_runtime.world.observation (an optional extension: without a
 * C compiler the numpy form is used, with the same results; tests compare the two).
 *
 * channels(dist, padded, padded_width, positions, goals, viewers, layers, fov, unreachable, obs)
 *     The eight channels of V viewers' F x F windows, written into ``obs`` (float32 V*8*F*F, zeroed
 *     by the caller), as build_observations defines them:
 *       0-3  the neighbour above, below, left, right of each window cell is one move closer to the
 *            viewer's goal: ``dist`` (int32 V*(F+2)*(F+2), the viewer's goal distances over its window
 *            and a ring of one cell around it; ``unreachable`` where no path) at that neighbour equals
 *            the cell's own distance minus one (never for an unreachable cell);
 *       4    obstacle: ``padded`` (uint8 Hp*Wp, the map with a border of F/2 blocked cells) at the cell;
 *       5    another agent of the viewer's layer on the cell (the viewer itself not);
 *       6    the viewer's own goal, when it lies in the window;
 *       7    the goal of every other agent seen, projected (clipped) onto the window's border.
 *     ``positions`` (int64 L*N*2) are the N agents' cells in each of L layers (map coordinates),
 *     ``goals`` (int64 N*2) theirs, ``viewers`` and ``layers`` (int64 V) each viewer's agent index and
 *     layer. Of two agents of one layer on one cell, the one with the larger index is seen (as the
 *     numpy form's occupancy map does). Keeps the GIL: it is short.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static inline int64_t clamp(int64_t v, int64_t lo, int64_t hi) { return v < lo ? lo : (v > hi ? hi : v); }

static PyObject *channels(PyObject *self, PyObject *args) {
    Py_buffer dist, padded, positions, goals, viewers, layers, obs;
    Py_ssize_t width, fov;
    long long unreachable;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*ny*y*y*y*nLw*", &dist, &padded, &width, &positions, &goals, &viewers, &layers, &fov, &unreachable, &obs))
        return NULL;
    PyObject *result = NULL;
    int32_t *occupant = NULL;
    const Py_ssize_t team = goals.len / (Py_ssize_t)(2 * sizeof(int64_t));
    const Py_ssize_t num_layers = team ? positions.len / (Py_ssize_t)(2 * sizeof(int64_t) * team) : 0;
    const Py_ssize_t num = viewers.len / (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t ring = fov + 2, window = fov * fov, cells = padded.len;
    const int64_t radius = fov / 2;
    if (fov < 1 || fov % 2 == 0 || width < fov || cells % width != 0 || cells / width < fov) {
        PyErr_SetString(PyExc_ValueError, "fov must be odd and positive, and padded a grid of at least fov x fov cells of width padded_width");
        goto done;
    }
    if (goals.len != team * 2 * (Py_ssize_t)sizeof(int64_t) || positions.len != num_layers * team * 2 * (Py_ssize_t)sizeof(int64_t) ||
        layers.len != viewers.len || viewers.len % (Py_ssize_t)sizeof(int64_t) != 0 ||
        dist.len != num * ring * ring * (Py_ssize_t)sizeof(int32_t) || obs.len != num * 8 * window * (Py_ssize_t)sizeof(float)) {
        PyErr_SetString(PyExc_ValueError, "buffer sizes disagree: dist V*(F+2)^2 int32, positions L*N*2 and goals N*2 int64, viewers and layers V int64, obs V*8*F*F float32");
        goto done;
    }
    const int64_t *pos = (const int64_t *)positions.buf, *goal = (const int64_t *)goals.buf;
    const int64_t *me = (const int64_t *)viewers.buf, *layer = (const int64_t *)layers.buf;
    const int32_t *d = (const int32_t *)dist.buf;
    const uint8_t *blocked = (const uint8_t *)padded.buf;
    float *out = (float *)obs.buf;
    const int64_t rows = cells / width;
    for (Py_ssize_t v = 0; v < num; v++) {
        if (me[v] < 0 || me[v] >= team || layer[v] < 0 || layer[v] >= num_layers) {
            PyErr_SetString(PyExc_IndexError, "a viewer or its layer is out of range");
            goto done;
        }
    }
    for (Py_ssize_t k = 0; k < num_layers * team; k++) {  /* every agent inside the padded map, off its border */
        const int64_t r = pos[2 * k] + radius, c = pos[2 * k + 1] + radius;
        if (r < radius || c < radius || r >= rows - radius || c >= width - radius) {
            PyErr_SetString(PyExc_ValueError, "an agent's cell is off the map");
            goto done;
        }
    }
    occupant = (int32_t *)malloc((size_t)(num_layers * cells) * sizeof(int32_t));
    if (occupant == NULL && num_layers * cells > 0) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t i = 0; i < num_layers * cells; i++) occupant[i] = -1;
    for (Py_ssize_t l = 0; l < num_layers; l++)
        for (Py_ssize_t k = 0; k < team; k++) {  /* ascending: of two on one cell the larger index stays */
            const int64_t *p = pos + 2 * (l * team + k);
            occupant[l * cells + (p[0] + radius) * width + p[1] + radius] = (int32_t)k;
        }
    for (Py_ssize_t v = 0; v < num; v++) {
        const int64_t *p = pos + 2 * (layer[v] * team + me[v]);
        const int64_t *g = goal + 2 * me[v];
        const int32_t *dv = d + v * ring * ring;
        float *o = out + v * 8 * window;
        const int32_t *occ = occupant + layer[v] * cells;
        for (int64_t i = 0; i < fov; i++)
            for (int64_t j = 0; j < fov; j++) {
                const int64_t cell = i * fov + j;
                const int32_t centre = dv[(i + 1) * ring + (j + 1)];
                const int64_t closer = centre == unreachable ? -2 : (int64_t)centre - 1;
                o[0 * window + cell] = dv[i * ring + (j + 1)] == closer;
                o[1 * window + cell] = dv[(i + 2) * ring + (j + 1)] == closer;
                o[2 * window + cell] = dv[(i + 1) * ring + j] == closer;
                o[3 * window + cell] = dv[(i + 1) * ring + (j + 2)] == closer;
                const int64_t flat = (p[0] + i) * width + (p[1] + j);  /* window cell (i, j) in the padded map */
                o[4 * window + cell] = blocked[flat] != 0;
                const int32_t other = occ[flat];
                if (other >= 0 && !(i == radius && j == radius)) {
                    o[5 * window + cell] = 1.0f;
                    const int64_t pr = clamp(goal[2 * other] - p[0], -radius, radius) + radius;
                    const int64_t pc = clamp(goal[2 * other + 1] - p[1], -radius, radius) + radius;
                    o[7 * window + pr * fov + pc] = 1.0f;
                }
            }
        const int64_t gr = g[0] - p[0], gc = g[1] - p[1];
        if (gr >= -radius && gr <= radius && gc >= -radius && gc <= radius) o[6 * window + (gr + radius) * fov + gc + radius] = 1.0f;
    }
    result = Py_None;
    Py_INCREF(result);
done:
    free(occupant);
    PyBuffer_Release(&dist);
    PyBuffer_Release(&padded);
    PyBuffer_Release(&positions);
    PyBuffer_Release(&goals);
    PyBuffer_Release(&viewers);
    PyBuffer_Release(&layers);
    PyBuffer_Release(&obs);
    return result;
}

static PyMethodDef methods[] = {
    {"channels", channels, METH_VARARGS,
     "channels(dist, padded, padded_width, positions, goals, viewers, layers, fov, unreachable, obs): the observation channels, into obs."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_observe", "Compiled observation channels (scrimp_runtime.world.observation).", -1, methods};

PyMODINIT_FUNC PyInit__observe(void) { return PyModule_Create(&module); }
