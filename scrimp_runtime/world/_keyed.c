/* Compiled keyed hashing of scrimp_runtime.world.keyed_random (an optional extension: without a C
 * compiler the numpy form is used, with the same results; tests compare the two).
 *
 * chain(state, words, out, count)
 *     SplitMix64 chained over a key's words, element by element: for every element i,
 *     h = splitmix(state ^ w0[i]), then h = splitmix(h ^ wk[i]) for each further word. A word is a
 *     Python int (taken modulo 2**64, the same for every element) or a buffer of N 8-byte integers
 *     (int64 or uint64: the same 64 bits), N the same for every buffer word. ``out`` receives, per
 *     element: with count == 0 the hash (N uint64); with count == -1 the uniform (h >> 11) * 2**-53
 *     (N float64, keyed_uniform); with count > 0 the uniforms of splitmix(h ^ k) for k < count
 *     (N * count float64, row-major: keyed_uniforms). The first word must be a buffer; at most
 *     MAX_WORDS words (the module's constant of that name).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>

#define MAX_WORDS 16

static inline uint64_t splitmix(uint64_t x) {
    uint64_t z = x + 0x9E3779B97F4A7C15ULL;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

static inline double uniform(uint64_t h) { return (double)(h >> 11) * (1.0 / 9007199254740992.0); }

static PyObject *chain(PyObject *self, PyObject *args) {
    unsigned long long state;
    PyObject *words;
    Py_buffer out;
    Py_ssize_t count;
    (void)self;
    if (!PyArg_ParseTuple(args, "KO!w*n", &state, &PyTuple_Type, &words, &out, &count)) return NULL;
    PyObject *result = NULL;
    Py_buffer buffers[MAX_WORDS];
    uint64_t scalars[MAX_WORDS];
    const uint64_t *arrays[MAX_WORDS];
    int held = 0;
    const Py_ssize_t num_words = PyTuple_GET_SIZE(words);
    Py_ssize_t n = -1;
    if (num_words < 1 || num_words > MAX_WORDS) {
        PyErr_SetString(PyExc_ValueError, "chain takes 1 to 16 words");
        goto done;
    }
    for (Py_ssize_t k = 0; k < num_words; k++) {
        PyObject *word = PyTuple_GET_ITEM(words, k);
        arrays[k] = NULL;
        if (PyLong_Check(word)) {
            if (k == 0) {
                PyErr_SetString(PyExc_TypeError, "the first word must be a buffer of 8-byte integers");
                goto done;
            }
            scalars[k] = (uint64_t)PyLong_AsUnsignedLongLongMask(word);
            if (PyErr_Occurred()) goto done;
            continue;
        }
        if (PyObject_GetBuffer(word, &buffers[held], PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) goto done;
        Py_buffer *view = &buffers[held++];
        const char *format = view->format ? view->format : "B";
        if (format[0] == '<' || format[0] == '=' || format[0] == '@') format++;
        if (view->itemsize != 8 || format[1] != '\0' || (format[0] != 'q' && format[0] != 'Q' && format[0] != 'l' && format[0] != 'L')) {
            PyErr_SetString(PyExc_TypeError, "array words must be int64 or uint64");
            goto done;
        }
        if (n < 0) n = view->len / 8;
        else if (view->len / 8 != n) {
            PyErr_SetString(PyExc_ValueError, "array words must have the same number of elements");
            goto done;
        }
        arrays[k] = (const uint64_t *)view->buf;
    }
    if (n < 0) {
        PyErr_SetString(PyExc_TypeError, "the first word must be a buffer of 8-byte integers");
        goto done;
    }
    const Py_ssize_t per = count > 0 ? count : 1;
    if (count < -1 || out.len != n * per * 8) {
        PyErr_SetString(PyExc_ValueError, "out must hold N values (count 0 or -1) or N*count values, 8 bytes each");
        goto done;
    }
    uint64_t *hashes = (uint64_t *)out.buf;
    double *floats = (double *)out.buf;
    for (Py_ssize_t i = 0; i < n; i++) {
        uint64_t h = (uint64_t)state;
        for (Py_ssize_t k = 0; k < num_words; k++) h = splitmix(h ^ (arrays[k] ? arrays[k][i] : scalars[k]));
        if (count == 0) hashes[i] = h;
        else if (count == -1) floats[i] = uniform(h);
        else
            for (Py_ssize_t j = 0; j < count; j++) floats[i * count + j] = uniform(splitmix(h ^ (uint64_t)j));
    }
    result = Py_None;
    Py_INCREF(result);
done:
    for (int k = 0; k < held; k++) PyBuffer_Release(&buffers[k]);
    PyBuffer_Release(&out);
    return result;
}

static PyMethodDef methods[] = {
    {"chain", chain, METH_VARARGS, "chain(state, words, out, count): SplitMix64 chained over the words, into out (hashes or uniforms)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_keyed", "Compiled keyed hashing (scrimp_runtime.world.keyed_random).", -1, methods};

PyMODINIT_FUNC PyInit__keyed(void) {
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && PyModule_AddIntConstant(m, "MAX_WORDS", MAX_WORDS) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
