/*
 * One-pass forward and backward of the attention-matrix quantizers (training fast path of
 * biloc_core.binary.quantizers; the torch expressions there are the reference and the fallback).
 *
 * The quantizers act on softmax probabilities (B, heads, N, M): tens of millions of elements per training step, where
 * the torch form costs 4 (forward) and ~14 (backward) memory passes. Here each direction is one pass. Arithmetic is
 * float32 in the same order as the torch expressions (no FMA contraction: built with -ffp-contract=off), so the
 * forward values are bit-equal (-fno-trapping-math, also in setup.py, lets the selects vectorise); the parameter gradients are sums, accumulated in double (torch sums float32 in
 * another order: they agree to float rounding).
 *
 * BinaryViT 1-bit (scalar alpha > 0), q = a / alpha:
 *   forward   y = clamp(round(q), 0, 1) * alpha
 *   backward  dL/da = g * [0 <= q <= 1];  dL/dalpha = sum g * ([0 <= q <= 1] * (round(q) - q) + [q > 1])
 * BHViT 2-bit (per head h: alpha_h > 0, zero point zp_h), x = 3 a, v = x / alpha_h + zp_h, r = round(v),
 * c = clamp(r, 0, 3), in = [0 <= r <= 3] (straight-through round, clamp on the rounded value):
 *   forward   y = c * alpha_h
 *   backward  dL/da = 3 g in;  dL/dalpha_h = sum g (c - in x / alpha_h);  dL/dzp_h = sum g alpha_h in
 * round() is round-half-to-even (torch.round): see round_even(); glibc's nearbyintf saves and restores the
 * floating-point environment on every call (~20 ns), which made a first version slower than torch.
 *
 * Python API (C-contiguous float32 buffers; the wrapper in quantizers.py checks shapes):
 *   bit_forward(a, alpha, out)                        -> None
 *   bit_backward(a, alpha, grad, grad_a)              -> float dL/dalpha
 *   two_forward(a, heads, inner, alpha, zp, out)      -> None        (inner = N * M: elements per (b, h) slice)
 *   two_backward(a, heads, inner, alpha, zp, grad, grad_a, grad_alpha f64[heads], grad_zp f64[heads]) -> None
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

/* Round half to even in the default rounding mode: adding 1.5 * 2^23 moves |v| < 2^22 into the binade where the
 * float spacing is 1, so the addition itself rounds (ties to even; 1.5 * 2^23 is even) and the subtraction is
 * exact. Larger |v| are returned unchanged: they only reach clamps whose result they do not change (v >= 2^22 is
 * above every level, v <= -2^22 below 0), and the masks [0 <= r <= L] are the same. Needs no FMA contraction and
 * no -ffast-math (both would break the two-step form). */
static inline float round_even(float v) {
    const float magic = 12582912.0f; /* 1.5 * 2^23 */
    const float r = (v + magic) - magic; /* computed unconditionally: the select below stays branch-free */
    return fabsf(v) < 4194304.0f ? r : v;
}

static inline float clampf(float v, float hi) { return v < 0.0f ? 0.0f : (v > hi ? hi : v); }

/* Elements per block: the elementwise part of a block is one vectorisable loop (no reductions, only selects), the
 * block's gradient terms are then summed in double by a short scalar loop with four accumulators. */
#define BLOCK 512

static double sum_block(const float *t, Py_ssize_t n) {
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    Py_ssize_t i = 0;
    for (; i + 4 <= n; i += 4) {
        s0 += t[i];
        s1 += t[i + 1];
        s2 += t[i + 2];
        s3 += t[i + 3];
    }
    for (; i < n; ++i) s0 += t[i];
    return (s0 + s1) + (s2 + s3);
}

static void bit_forward(const float *restrict a, Py_ssize_t n, float alpha, float *restrict out) {
    for (Py_ssize_t i = 0; i < n; ++i) out[i] = clampf(round_even(a[i] / alpha), 1.0f) * alpha;
}

static double bit_backward(const float *restrict a, const float *restrict g, Py_ssize_t n, float alpha,
                           float *restrict grad_a) {
    float terms[BLOCK];
    double acc = 0.0;
    for (Py_ssize_t b = 0; b < n; b += BLOCK) {
        const Py_ssize_t m = n - b < BLOCK ? n - b : BLOCK;
        const float *ab = a + b, *gb = g + b;
        float *gab = grad_a + b;
        for (Py_ssize_t i = 0; i < m; ++i) {
            const float q = ab[i] / alpha;
            const int middle = (q >= 0.0f) & (q <= 1.0f);
            const float frac = round_even(q) - q;
            const float coef = middle ? frac : (q > 1.0f ? 1.0f : 0.0f);
            gab[i] = middle ? gb[i] : 0.0f;
            terms[i] = coef * gb[i];
        }
        acc += sum_block(terms, m);
    }
    return acc;
}

static void two_forward(const float *restrict a, Py_ssize_t slices, Py_ssize_t heads, Py_ssize_t inner,
                        const float *alpha, const float *zp, float *restrict out) {
    for (Py_ssize_t s = 0; s < slices; ++s) {
        const float al = alpha[s % heads], z = zp[s % heads];
        const float *as = a + s * inner;
        float *os = out + s * inner;
        for (Py_ssize_t i = 0; i < inner; ++i) os[i] = clampf(round_even(3.0f * as[i] / al + z), 3.0f) * al;
    }
}

static void two_backward(const float *restrict a, const float *restrict g, Py_ssize_t slices, Py_ssize_t heads,
                         Py_ssize_t inner, const float *alpha, const float *zp, float *restrict grad_a,
                         double *grad_alpha, double *grad_zp) {
    float t_alpha[BLOCK], t_in[BLOCK];
    for (Py_ssize_t h = 0; h < heads; ++h) grad_alpha[h] = grad_zp[h] = 0.0;
    for (Py_ssize_t s = 0; s < slices; ++s) {
        const Py_ssize_t h = s % heads;
        const float al = alpha[h], z = zp[h];
        double acc_alpha = 0.0, acc_in = 0.0;
        for (Py_ssize_t b = 0; b < inner; b += BLOCK) {
            const Py_ssize_t m = inner - b < BLOCK ? inner - b : BLOCK;
            const float *ab = a + s * inner + b, *gb = g + s * inner + b;
            float *gab = grad_a + s * inner + b;
            for (Py_ssize_t i = 0; i < m; ++i) {
                const float ratio = 3.0f * ab[i] / al;
                const float r = round_even(ratio + z);
                const int in = (r >= 0.0f) & (r <= 3.0f);
                const float c = clampf(r, 3.0f);
                gab[i] = in ? 3.0f * gb[i] : 0.0f;
                t_alpha[i] = gb[i] * (in ? c - ratio : c);
                t_in[i] = in ? gb[i] : 0.0f;
            }
            acc_alpha += sum_block(t_alpha, m);
            acc_in += sum_block(t_in, m);
        }
        grad_alpha[h] += acc_alpha;
        grad_zp[h] += acc_in * (double)al;
    }
}

/* ---- CPython binding ------------------------------------------------------------------------------------------ */

static int get_f32(PyObject *obj, Py_buffer *view, int writable, const char *name) {
    if (PyObject_GetBuffer(obj, view, (writable ? PyBUF_WRITABLE : 0) | PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return -1;
    if (view->itemsize != 4 || view->format == NULL || view->format[0] != 'f' || view->format[1] != '\0') {
        PyErr_Format(PyExc_TypeError, "%s: expected a float32 buffer, got format %s", name,
                     view->format ? view->format : "?");
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static int get_f64(PyObject *obj, Py_buffer *view, Py_ssize_t n, const char *name) {
    if (PyObject_GetBuffer(obj, view, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    if (view->itemsize != 8 || view->format == NULL || view->format[0] != 'd' || view->len != n * 8) {
        PyErr_Format(PyExc_TypeError, "%s: expected %zd float64 values", name, n);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static void release_all(Py_buffer *views, int n) {
    for (int i = 0; i < n; ++i) PyBuffer_Release(&views[i]);
}

/* Acquire n float32 buffers (writable where flagged); on failure nothing stays acquired. */
static int acquire_f32(PyObject *const *objs, const int *writable, const char *const *names, int n, Py_buffer *views) {
    for (int i = 0; i < n; ++i) {
        if (get_f32(objs[i], &views[i], writable[i], names[i]) < 0) {
            release_all(views, i);
            return -1;
        }
    }
    return 0;
}

/* Every buffer holds as many bytes as the first one. */
static int same_lengths(Py_buffer *views, int n, const char *const *names) {
    for (int i = 1; i < n; ++i) {
        if (views[i].len != views[0].len) {
            PyErr_Format(PyExc_ValueError, "%s: %zd bytes, expected %zd", names[i], views[i].len, views[0].len);
            return -1;
        }
    }
    return 0;
}

static PyObject *py_bit_forward(PyObject *self, PyObject *args) {
    static const char *const names[] = {"a", "out"};
    static const int writable[] = {0, 1};
    PyObject *objs[2];
    Py_buffer v[2];
    float alpha;
    (void)self;
    if (!PyArg_ParseTuple(args, "OfO", &objs[0], &alpha, &objs[1])) return NULL;
    if (acquire_f32(objs, writable, names, 2, v) < 0) return NULL;
    if (same_lengths(v, 2, names) == 0) {
        Py_BEGIN_ALLOW_THREADS bit_forward(v[0].buf, v[0].len / 4, alpha, v[1].buf);
        Py_END_ALLOW_THREADS
    }
    release_all(v, 2);
    if (PyErr_Occurred()) return NULL;
    Py_RETURN_NONE;
}

static PyObject *py_bit_backward(PyObject *self, PyObject *args) {
    static const char *const names[] = {"a", "grad", "grad_a"};
    static const int writable[] = {0, 0, 1};
    PyObject *objs[3];
    Py_buffer v[3];
    float alpha;
    double acc = 0.0;
    (void)self;
    if (!PyArg_ParseTuple(args, "OfOO", &objs[0], &alpha, &objs[1], &objs[2])) return NULL;
    if (acquire_f32(objs, writable, names, 3, v) < 0) return NULL;
    if (same_lengths(v, 3, names) == 0) {
        Py_BEGIN_ALLOW_THREADS acc = bit_backward(v[0].buf, v[1].buf, v[0].len / 4, alpha, v[2].buf);
        Py_END_ALLOW_THREADS
    }
    release_all(v, 3);
    if (PyErr_Occurred()) return NULL;
    return PyFloat_FromDouble(acc);
}

/* The number of (b, h) slices of a (heads x inner values each) with alpha and zp of one value per head. */
static int two_slices(Py_buffer *a, Py_buffer *alpha, Py_buffer *zp, Py_ssize_t heads, Py_ssize_t inner,
                      Py_ssize_t *slices) {
    if (heads < 1 || inner < 1 || (a->len / 4) % (heads * inner) != 0) {
        PyErr_Format(PyExc_ValueError, "a: %zd values is not a whole number of (heads=%zd) x (inner=%zd) blocks",
                     a->len / 4, heads, inner);
        return -1;
    }
    if (alpha->len != heads * 4 || zp->len != heads * 4) {
        PyErr_Format(PyExc_ValueError, "alpha and zp must hold %zd float32 values", heads);
        return -1;
    }
    *slices = a->len / 4 / inner;
    return 0;
}

static PyObject *py_two_forward(PyObject *self, PyObject *args) {
    static const char *const names[] = {"a", "out", "alpha", "zp"};
    static const int writable[] = {0, 1, 0, 0};
    PyObject *objs[4];
    Py_buffer v[4];
    Py_ssize_t heads, inner, slices = 0;
    (void)self;
    if (!PyArg_ParseTuple(args, "OnnOOO", &objs[0], &heads, &inner, &objs[2], &objs[3], &objs[1])) return NULL;
    if (acquire_f32(objs, writable, names, 4, v) < 0) return NULL;
    if (same_lengths(v, 2, names) == 0 && two_slices(&v[0], &v[2], &v[3], heads, inner, &slices) == 0) {
        Py_BEGIN_ALLOW_THREADS two_forward(v[0].buf, slices, heads, inner, v[2].buf, v[3].buf, v[1].buf);
        Py_END_ALLOW_THREADS
    }
    release_all(v, 4);
    if (PyErr_Occurred()) return NULL;
    Py_RETURN_NONE;
}

static PyObject *py_two_backward(PyObject *self, PyObject *args) {
    static const char *const names[] = {"a", "grad", "grad_a", "alpha", "zp"};
    static const int writable[] = {0, 0, 1, 0, 0};
    PyObject *objs[5], *gal_o, *gzp_o;
    Py_buffer v[5], gal, gzp;
    Py_ssize_t heads, inner, slices = 0;
    (void)self;
    if (!PyArg_ParseTuple(args, "OnnOOOOOO", &objs[0], &heads, &inner, &objs[3], &objs[4], &objs[1], &objs[2], &gal_o,
                          &gzp_o))
        return NULL;
    if (acquire_f32(objs, writable, names, 5, v) < 0) return NULL;
    if (get_f64(gal_o, &gal, heads, "grad_alpha") < 0) {
        release_all(v, 5);
        return NULL;
    }
    if (get_f64(gzp_o, &gzp, heads, "grad_zp") < 0) {
        PyBuffer_Release(&gal);
        release_all(v, 5);
        return NULL;
    }
    if (same_lengths(v, 3, names) == 0 && two_slices(&v[0], &v[3], &v[4], heads, inner, &slices) == 0) {
        Py_BEGIN_ALLOW_THREADS two_backward(v[0].buf, v[1].buf, slices, heads, inner, v[3].buf, v[4].buf, v[2].buf,
                                            gal.buf, gzp.buf);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&gzp);
    PyBuffer_Release(&gal);
    release_all(v, 5);
    if (PyErr_Occurred()) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"bit_forward", py_bit_forward, METH_VARARGS, "BinaryViT 1-bit attention quantizer, forward."},
    {"bit_backward", py_bit_backward, METH_VARARGS, "BinaryViT 1-bit attention quantizer, backward."},
    {"two_forward", py_two_forward, METH_VARARGS, "BHViT 2-bit attention quantizer, forward."},
    {"two_backward", py_two_backward, METH_VARARGS, "BHViT 2-bit attention quantizer, backward."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_attnquant",
                                    "One-pass attention-matrix quantizers (see biloc_core/binary/_attnquant.c).", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__attnquant(void) { return PyModule_Create(&module); }
