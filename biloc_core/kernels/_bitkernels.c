/* _bitkernels.c - thin CPython binding of the C kernel core (csrc/). Buffers in, buffers out: the Python wrapper
 * (biloc_core/kernels/__init__.py) allocates and shapes the NumPy arrays; this layer checks that every buffer is
 * large enough for the sizes given, releases the GIL and calls the core. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <string.h>

#include "csrc/bitkernels.h"

typedef struct {
    Py_buffer view;
    int held;
} bkbuf;

static void bkbuf_release(bkbuf *b) {
    if (b->held) PyBuffer_Release(&b->view);
    b->held = 0;
}

/* o may be None when optional; need = minimum size in bytes */
static int bkbuf_get(PyObject *o, bkbuf *b, int writable, int optional, size_t need, const char *name) {
    b->held = 0;
    if (o == Py_None) {
        if (optional) return 0;
        PyErr_Format(PyExc_ValueError, "%s: expected a buffer, found None", name);
        return -1;
    }
    if (PyObject_GetBuffer(o, &b->view, (writable ? PyBUF_WRITABLE : 0) | PyBUF_C_CONTIGUOUS) < 0) return -1;
    b->held = 1;
    if ((size_t)b->view.len < need) {
        PyErr_Format(PyExc_ValueError, "%s: expected at least %zu bytes, found %zd", name, need, b->view.len);
        bkbuf_release(b);
        return -1;
    }
    return 0;
}

static void *bkbuf_ptr(bkbuf *b) { return b->held ? b->view.buf : NULL; }

static PyObject *bk_raise(int rc) {
    PyErr_Format(rc == BK_ERR_UNSUPPORTED ? PyExc_RuntimeError : PyExc_ValueError, "bitkernels: %s (code %d)",
                 bk_error_string(rc), rc);
    return NULL;
}

/* extent in elements of a strided 2-D view with non-negative strides */
static size_t extent2(size_t m, size_t k, Py_ssize_t sm, Py_ssize_t sk) {
    if (m == 0 || k == 0) return 0;
    return (m - 1) * (size_t)sm + (k - 1) * (size_t)sk + 1;
}

static PyObject *py_path_info(PyObject *self, PyObject *args) {
    int path;
    (void)self;
    if (!PyArg_ParseTuple(args, "i", &path)) return NULL;
    return Py_BuildValue("(sii)", bk_path_name(path), bk_path_compiled(path), bk_path_supported(path));
}

static PyObject *py_best_path(PyObject *self, PyObject *noargs) {
    (void)self, (void)noargs;
    return PyLong_FromLong(bk_best_path());
}

static PyObject *py_resolve_path(PyObject *self, PyObject *args) {
    int path;
    (void)self;
    if (!PyArg_ParseTuple(args, "i", &path)) return NULL;
    return PyLong_FromLong(bk_resolve_path(path));
}

static PyObject *py_pack_rows(PyObject *self, PyObject *args) {
    PyObject *ox, *ooff, *oout;
    Py_ssize_t M, K, sm, sk, ldo;
    int path, rc;
    bkbuf x, off, out;
    (void)self;
    if (!PyArg_ParseTuple(args, "OnnnnOOni", &ox, &M, &K, &sm, &sk, &ooff, &oout, &ldo, &path)) return NULL;
    if (M < 0 || K < 0 || sm < 0 || sk < 0 || ldo < 0) return bk_raise(BK_ERR_ARG);
    if (bkbuf_get(ox, &x, 0, 0, 4 * extent2((size_t)M, (size_t)K, sm, sk), "x")) return NULL;
    if (bkbuf_get(ooff, &off, 0, 1, 4 * (size_t)K, "offset")) return bkbuf_release(&x), NULL;
    if (bkbuf_get(oout, &out, 1, 0, 8 * (size_t)M * (size_t)ldo, "out"))
        return bkbuf_release(&x), bkbuf_release(&off), NULL;
    Py_BEGIN_ALLOW_THREADS rc = bk_pack_rows_f32((const float *)bkbuf_ptr(&x), (size_t)M, (size_t)K, sm, sk,
                                                 (const float *)bkbuf_ptr(&off), (uint64_t *)bkbuf_ptr(&out),
                                                 (size_t)ldo, path);
    Py_END_ALLOW_THREADS bkbuf_release(&x);
    bkbuf_release(&off);
    bkbuf_release(&out);
    if (rc) return bk_raise(rc);
    Py_RETURN_NONE;
}

static PyObject *py_pack_levels(PyObject *self, PyObject *args) {
    PyObject *ox, *oout;
    Py_ssize_t M, K, sm, sk, ldo, pstride;
    int planes, rc;
    bkbuf x, out;
    (void)self;
    if (!PyArg_ParseTuple(args, "OnnnniOnn", &ox, &M, &K, &sm, &sk, &planes, &oout, &ldo, &pstride)) return NULL;
    if (M < 0 || K < 0 || sm < 0 || sk < 0 || ldo < 0 || pstride < 0 || planes < 1) return bk_raise(BK_ERR_ARG);
    if (bkbuf_get(ox, &x, 0, 0, 4 * extent2((size_t)M, (size_t)K, sm, sk), "x")) return NULL;
    if (bkbuf_get(oout, &out, 1, 0, 8 * ((size_t)(planes - 1) * (size_t)pstride + (size_t)M * (size_t)ldo), "out"))
        return bkbuf_release(&x), NULL;
    Py_BEGIN_ALLOW_THREADS rc =
        bk_pack_levels_f32((const float *)bkbuf_ptr(&x), (size_t)M, (size_t)K, sm, sk, planes,
                           (uint64_t *)bkbuf_ptr(&out), (size_t)ldo, (size_t)pstride);
    Py_END_ALLOW_THREADS bkbuf_release(&x);
    bkbuf_release(&out);
    if (rc) return bk_raise(rc);
    Py_RETURN_NONE;
}

static PyObject *py_pack_panels_f32(PyObject *self, PyObject *args) {
    PyObject *ox, *oout;
    Py_ssize_t N, K, sn, sk;
    int rc;
    bkbuf x, out;
    (void)self;
    if (!PyArg_ParseTuple(args, "OnnnnO", &ox, &N, &K, &sn, &sk, &oout)) return NULL;
    if (N < 0 || K < 0 || sn < 0 || sk < 0) return bk_raise(BK_ERR_ARG);
    if (bkbuf_get(ox, &x, 0, 0, 4 * extent2((size_t)N, (size_t)K, sn, sk), "x")) return NULL;
    if (bkbuf_get(oout, &out, 1, 0, 8 * bk_panel_words((size_t)N, bk_words((size_t)K)), "out"))
        return bkbuf_release(&x), NULL;
    Py_BEGIN_ALLOW_THREADS rc =
        bk_pack_panels_f32((const float *)bkbuf_ptr(&x), (size_t)N, (size_t)K, sn, sk, (uint64_t *)bkbuf_ptr(&out));
    Py_END_ALLOW_THREADS bkbuf_release(&x);
    bkbuf_release(&out);
    if (rc) return bk_raise(rc);
    Py_RETURN_NONE;
}

static PyObject *py_pack_panels(PyObject *self, PyObject *args) {
    PyObject *orows, *oout;
    Py_ssize_t N, kw, ldr;
    bkbuf rows, out;
    (void)self;
    if (!PyArg_ParseTuple(args, "OnnnO", &orows, &N, &kw, &ldr, &oout)) return NULL;
    if (N < 0 || kw < 0 || ldr < kw) return bk_raise(BK_ERR_ARG);
    if (bkbuf_get(orows, &rows, 0, 0, N ? 8 * ((size_t)(N - 1) * (size_t)ldr + (size_t)kw) : 0, "rows")) return NULL;
    if (bkbuf_get(oout, &out, 1, 0, 8 * bk_panel_words((size_t)N, (size_t)kw), "out"))
        return bkbuf_release(&rows), NULL;
    bk_pack_panels((const uint64_t *)bkbuf_ptr(&rows), (size_t)N, (size_t)kw, (size_t)ldr, (uint64_t *)bkbuf_ptr(&out));
    bkbuf_release(&rows);
    bkbuf_release(&out);
    Py_RETURN_NONE;
}

static PyObject *py_pack_conv_weights(PyObject *self, PyObject *args) {
    PyObject *ow, *oout;
    Py_ssize_t Cout, cin_g, kh, kw, groups;
    int rc;
    bkbuf w, out;
    (void)self;
    if (!PyArg_ParseTuple(args, "OnnnnnO", &ow, &Cout, &cin_g, &kh, &kw, &groups, &oout)) return NULL;
    if (Cout <= 0 || cin_g <= 0 || kh <= 0 || kw <= 0 || groups <= 0 || Cout % groups) return bk_raise(BK_ERR_ARG);
    if (bkbuf_get(ow, &w, 0, 0, 4 * (size_t)(Cout * cin_g * kh * kw), "w")) return NULL;
    if (bkbuf_get(oout, &out, 1, 0,
                  8 * bk_conv_weight_words((size_t)Cout, (size_t)cin_g, (size_t)kh, (size_t)kw, (size_t)groups), "out"))
        return bkbuf_release(&w), NULL;
    rc = bk_pack_conv_weights_f32((const float *)bkbuf_ptr(&w), (size_t)Cout, (size_t)cin_g, (size_t)kh, (size_t)kw,
                                  (size_t)groups, (uint64_t *)bkbuf_ptr(&out), NULL);
    bkbuf_release(&w);
    bkbuf_release(&out);
    if (rc) return bk_raise(rc);
    Py_RETURN_NONE;
}

static PyObject *py_thresholds(PyObject *self, PyObject *args) {
    PyObject *os, *ob, *othr, *oflip;
    Py_ssize_t N, K;
    int rc;
    bkbuf s, b, thr, flip;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOnnOO", &os, &ob, &N, &K, &othr, &oflip)) return NULL;
    if (N < 0 || K < 0) return bk_raise(BK_ERR_ARG);
    if (bkbuf_get(os, &s, 0, 1, 4 * (size_t)N, "scale")) return NULL;
    if (bkbuf_get(ob, &b, 0, 1, 4 * (size_t)N, "bias")) return bkbuf_release(&s), NULL;
    if (bkbuf_get(othr, &thr, 1, 0, 4 * (size_t)N, "thr")) return bkbuf_release(&s), bkbuf_release(&b), NULL;
    if (bkbuf_get(oflip, &flip, 1, 0, (size_t)N, "flip"))
        return bkbuf_release(&s), bkbuf_release(&b), bkbuf_release(&thr), NULL;
    rc = bk_thresholds_from_affine((const float *)bkbuf_ptr(&s), (const float *)bkbuf_ptr(&b), (size_t)N, (size_t)K,
                                   (int32_t *)bkbuf_ptr(&thr), (uint8_t *)bkbuf_ptr(&flip));
    bkbuf_release(&s);
    bkbuf_release(&b);
    bkbuf_release(&thr);
    bkbuf_release(&flip);
    if (rc) return bk_raise(rc);
    Py_RETURN_NONE;
}

/* gemm(op, a, M, lda, planes, plane_stride, w, N, K, kw, corr, ldcorr, out_kind, scale, bias, thr, flip, out, ldo,
 *      path, threads) */
static PyObject *py_gemm(PyObject *self, PyObject *args) {
    PyObject *oa, *ow, *ocorr, *os, *ob, *othr, *oflip, *oout;
    Py_ssize_t M, lda, pstride, N, K, kw, ldcorr, ldo;
    int op, planes, out_kind, path, threads, rc;
    bkbuf a, w, corr, s, b, thr, flip, out;
    bk_gemm_desc d;
    size_t out_need;
    (void)self;
    if (!PyArg_ParseTuple(args, "iOnninOnnnOniOOOOOnii", &op, &oa, &M, &lda, &planes, &pstride, &ow, &N, &K, &kw,
                          &ocorr, &ldcorr, &out_kind, &os, &ob, &othr, &oflip, &oout, &ldo, &path, &threads))
        return NULL;
    if (M < 0 || lda < 0 || planes < 1 || pstride < 0 || N < 0 || K < 0 || kw < 0 || ldcorr < 0 || ldo < 0)
        return bk_raise(BK_ERR_ARG);
    out_need = M == 0 ? 0
               : out_kind == BK_OUT_BITS
                   ? (size_t)(M - 1) * (size_t)ldo + (size_t)(N + 7) / 8
                   : 4 * ((size_t)(M - 1) * (size_t)ldo + (size_t)N);
    memset(&a, 0, sizeof(a)), memset(&w, 0, sizeof(w)), memset(&corr, 0, sizeof(corr)), memset(&s, 0, sizeof(s));
    memset(&b, 0, sizeof(b)), memset(&thr, 0, sizeof(thr)), memset(&flip, 0, sizeof(flip));
    memset(&out, 0, sizeof(out));
    if (bkbuf_get(oa, &a, 0, 0, M ? 8 * ((size_t)(planes - 1) * (size_t)pstride + (size_t)(M - 1) * (size_t)lda + (size_t)kw) : 0, "a") ||
        bkbuf_get(ow, &w, 0, 0, 8 * bk_panel_words((size_t)N, (size_t)kw), "w") ||
        bkbuf_get(ocorr, &corr, 0, 1, M ? 4 * ((size_t)(M - 1) * (size_t)ldcorr + (size_t)N) : 0, "corr") ||
        bkbuf_get(os, &s, 0, 1, 4 * (size_t)N, "scale") || bkbuf_get(ob, &b, 0, 1, 4 * (size_t)N, "bias") ||
        bkbuf_get(othr, &thr, 0, 1, 4 * (size_t)N, "thr") || bkbuf_get(oflip, &flip, 0, 1, (size_t)N, "flip") ||
        bkbuf_get(oout, &out, 1, 0, out_need, "out")) {
        bkbuf_release(&a), bkbuf_release(&w), bkbuf_release(&corr), bkbuf_release(&s), bkbuf_release(&b);
        bkbuf_release(&thr), bkbuf_release(&flip), bkbuf_release(&out);
        return NULL;
    }
    memset(&d, 0, sizeof(d));
    d.op = op;
    d.a = (const uint64_t *)bkbuf_ptr(&a);
    d.M = (size_t)M;
    d.lda = (size_t)lda;
    d.planes = planes;
    d.plane_stride = (size_t)pstride;
    d.w = (const uint64_t *)bkbuf_ptr(&w);
    d.N = (size_t)N;
    d.K = (size_t)K;
    d.kw = (size_t)kw;
    d.corr = (const int32_t *)bkbuf_ptr(&corr);
    d.ldcorr = (size_t)ldcorr;
    d.out_kind = out_kind;
    d.scale = (const float *)bkbuf_ptr(&s);
    d.bias = (const float *)bkbuf_ptr(&b);
    d.thr = (const int32_t *)bkbuf_ptr(&thr);
    d.flip = (const uint8_t *)bkbuf_ptr(&flip);
    d.out = bkbuf_ptr(&out);
    d.ldo = (size_t)ldo;
    Py_BEGIN_ALLOW_THREADS rc = bk_gemm(&d, path, threads);
    Py_END_ALLOW_THREADS bkbuf_release(&a), bkbuf_release(&w), bkbuf_release(&corr), bkbuf_release(&s);
    bkbuf_release(&b), bkbuf_release(&thr), bkbuf_release(&flip), bkbuf_release(&out);
    if (rc) return bk_raise(rc);
    Py_RETURN_NONE;
}

/* conv2d(x, N, C, H, W, sn, sc, sh, sw, offset, groups, kh, kw, sth, stw, ph, pw, dh, dw, w, Cout, out_kind,
 *        scale, bias, thr, flip, out, path, threads) */
static PyObject *py_conv2d(PyObject *self, PyObject *args) {
    PyObject *ox, *ooff, *ow, *os, *ob, *othr, *oflip, *oout;
    Py_ssize_t N, C, H, W, sn, sc, sh, sw, groups, kh, kw, sth, stw, ph, pw, dh, dw, Cout;
    int out_kind, path, threads, rc;
    bkbuf x, off, w, s, b, thr, flip, out;
    bk_conv_desc d;
    size_t OH, OW, x_need, out_need;
    (void)self;
    if (!PyArg_ParseTuple(args, "OnnnnnnnnOnnnnnnnnnOniOOOOOii", &ox, &N, &C, &H, &W, &sn, &sc, &sh, &sw, &ooff,
                          &groups, &kh, &kw, &sth, &stw, &ph, &pw, &dh, &dw, &ow, &Cout, &out_kind, &os, &ob, &othr,
                          &oflip, &oout, &path, &threads))
        return NULL;
    if (N <= 0 || C <= 0 || H <= 0 || W <= 0 || sn < 0 || sc < 0 || sh < 0 || sw < 0 || groups <= 0 || kh <= 0 ||
        kw <= 0 || sth <= 0 || stw <= 0 || ph < 0 || pw < 0 || dh <= 0 || dw <= 0 || Cout <= 0 || C % groups ||
        Cout % groups)
        return bk_raise(BK_ERR_ARG);
    OH = bk_conv_out_dim((size_t)H, (size_t)kh, (size_t)sth, (size_t)ph, (size_t)dh);
    OW = bk_conv_out_dim((size_t)W, (size_t)kw, (size_t)stw, (size_t)pw, (size_t)dw);
    if (OH == 0 || OW == 0) return bk_raise(BK_ERR_ARG);
    x_need = 4 * ((size_t)(N - 1) * (size_t)sn + (size_t)(C - 1) * (size_t)sc + (size_t)(H - 1) * (size_t)sh +
                  (size_t)(W - 1) * (size_t)sw + 1);
    out_need = (size_t)N * OH * OW * (out_kind == BK_OUT_BITS ? 8 * bk_words((size_t)Cout) : 4 * (size_t)Cout);
    memset(&x, 0, sizeof(x)), memset(&off, 0, sizeof(off)), memset(&w, 0, sizeof(w)), memset(&s, 0, sizeof(s));
    memset(&b, 0, sizeof(b)), memset(&thr, 0, sizeof(thr)), memset(&flip, 0, sizeof(flip));
    memset(&out, 0, sizeof(out));
    if (bkbuf_get(ox, &x, 0, 0, x_need, "x") || bkbuf_get(ooff, &off, 0, 1, 4 * (size_t)C, "offset") ||
        bkbuf_get(ow, &w, 0, 0,
                  8 * bk_conv_weight_words((size_t)Cout, (size_t)(C / groups), (size_t)kh, (size_t)kw, (size_t)groups),
                  "w") ||
        bkbuf_get(os, &s, 0, 1, 4 * (size_t)Cout, "scale") || bkbuf_get(ob, &b, 0, 1, 4 * (size_t)Cout, "bias") ||
        bkbuf_get(othr, &thr, 0, 1, 4 * (size_t)Cout, "thr") || bkbuf_get(oflip, &flip, 0, 1, (size_t)Cout, "flip") ||
        bkbuf_get(oout, &out, 1, 0, out_need, "out")) {
        bkbuf_release(&x), bkbuf_release(&off), bkbuf_release(&w), bkbuf_release(&s), bkbuf_release(&b);
        bkbuf_release(&thr), bkbuf_release(&flip), bkbuf_release(&out);
        return NULL;
    }
    memset(&d, 0, sizeof(d));
    d.x = (const float *)bkbuf_ptr(&x);
    d.N = (size_t)N, d.C = (size_t)C, d.H = (size_t)H, d.W = (size_t)W;
    d.sn = sn, d.sc = sc, d.sh = sh, d.sw = sw;
    d.offset = (const float *)bkbuf_ptr(&off);
    d.groups = (size_t)groups, d.kh = (size_t)kh, d.kw = (size_t)kw;
    d.stride_h = (size_t)sth, d.stride_w = (size_t)stw, d.pad_h = (size_t)ph, d.pad_w = (size_t)pw;
    d.dil_h = (size_t)dh, d.dil_w = (size_t)dw;
    d.w = (const uint64_t *)bkbuf_ptr(&w);
    d.Cout = (size_t)Cout;
    d.out_kind = out_kind;
    d.scale = (const float *)bkbuf_ptr(&s);
    d.bias = (const float *)bkbuf_ptr(&b);
    d.thr = (const int32_t *)bkbuf_ptr(&thr);
    d.flip = (const uint8_t *)bkbuf_ptr(&flip);
    d.out = bkbuf_ptr(&out);
    Py_BEGIN_ALLOW_THREADS rc = bk_conv2d(&d, path, threads);
    Py_END_ALLOW_THREADS bkbuf_release(&x), bkbuf_release(&off), bkbuf_release(&w), bkbuf_release(&s);
    bkbuf_release(&b), bkbuf_release(&thr), bkbuf_release(&flip), bkbuf_release(&out);
    if (rc) return bk_raise(rc);
    Py_RETURN_NONE;
}

/* linear(x, M, K, sm, offset, w, N, out_kind, scale, bias, thr, flip, out, ldo, path, threads) */
static PyObject *py_linear(PyObject *self, PyObject *args) {
    PyObject *ox, *ooff, *ow, *os, *ob, *othr, *oflip, *oout;
    Py_ssize_t M, K, sm, N, ldo;
    int out_kind, path, threads, rc;
    bkbuf x, off, w, s, b, thr, flip, out;
    size_t out_need;
    (void)self;
    if (!PyArg_ParseTuple(args, "OnnnOOniOOOOOnii", &ox, &M, &K, &sm, &ooff, &ow, &N, &out_kind, &os, &ob, &othr,
                          &oflip, &oout, &ldo, &path, &threads))
        return NULL;
    if (M < 0 || K < 0 || sm < K || N < 0 || ldo < 0) return bk_raise(BK_ERR_ARG);
    out_need = M == 0 ? 0
               : out_kind == BK_OUT_BITS ? (size_t)(M - 1) * (size_t)ldo + (size_t)(N + 7) / 8
                                         : 4 * ((size_t)(M - 1) * (size_t)ldo + (size_t)N);
    memset(&x, 0, sizeof(x)), memset(&off, 0, sizeof(off)), memset(&w, 0, sizeof(w)), memset(&s, 0, sizeof(s));
    memset(&b, 0, sizeof(b)), memset(&thr, 0, sizeof(thr)), memset(&flip, 0, sizeof(flip));
    memset(&out, 0, sizeof(out));
    if (bkbuf_get(ox, &x, 0, 0, 4 * extent2((size_t)M, (size_t)K, sm, 1), "x") ||
        bkbuf_get(ooff, &off, 0, 1, 4 * (size_t)K, "offset") ||
        bkbuf_get(ow, &w, 0, 0, 8 * bk_panel_words((size_t)N, bk_words((size_t)K)), "w") ||
        bkbuf_get(os, &s, 0, 1, 4 * (size_t)N, "scale") || bkbuf_get(ob, &b, 0, 1, 4 * (size_t)N, "bias") ||
        bkbuf_get(othr, &thr, 0, 1, 4 * (size_t)N, "thr") || bkbuf_get(oflip, &flip, 0, 1, (size_t)N, "flip") ||
        bkbuf_get(oout, &out, 1, 0, out_need, "out")) {
        bkbuf_release(&x), bkbuf_release(&off), bkbuf_release(&w), bkbuf_release(&s), bkbuf_release(&b);
        bkbuf_release(&thr), bkbuf_release(&flip), bkbuf_release(&out);
        return NULL;
    }
    if (out_kind == BK_OUT_BITS && !thr.held) {
        bkbuf_release(&x), bkbuf_release(&off), bkbuf_release(&w), bkbuf_release(&s), bkbuf_release(&b);
        bkbuf_release(&flip), bkbuf_release(&out);
        return bk_raise(BK_ERR_ARG);
    }
    Py_BEGIN_ALLOW_THREADS rc = bk_linear_f32(
        (const float *)bkbuf_ptr(&x), (size_t)M, (size_t)K, sm, (const float *)bkbuf_ptr(&off),
        (const uint64_t *)bkbuf_ptr(&w), (size_t)N, out_kind, (const float *)bkbuf_ptr(&s),
        (const float *)bkbuf_ptr(&b), (const int32_t *)bkbuf_ptr(&thr), (const uint8_t *)bkbuf_ptr(&flip),
        bkbuf_ptr(&out), (size_t)ldo, path, threads);
    Py_END_ALLOW_THREADS bkbuf_release(&x), bkbuf_release(&off), bkbuf_release(&w), bkbuf_release(&s);
    bkbuf_release(&b), bkbuf_release(&thr), bkbuf_release(&flip), bkbuf_release(&out);
    if (rc) return bk_raise(rc);
    Py_RETURN_NONE;
}

/* rprelu(y, affine_scale, affine_shift, res, M, C, period, gamma, slope, zeta, out, accumulate): the deploy
 * runtime's ``RPReLU(norm(y) + res)`` in one pass over (M, C) float32 rows. Per element, in this order and with
 * separate IEEE single operations (the module is built with -ffp-contract=off, so nothing becomes an FMA):
 *     a = affine given ? y * affine_scale[j] + affine_shift[j] : y     (a folded BatchNorm: x * s + t)
 *     t = res given ? a + res[i, j mod period] : a;  u = t - gamma[j];  v = u >= 0 ? u : slope[j] * u;
 *     w = v + zeta[j];  out = accumulate ? out + w : w
 * = the torch ops of the training model's ``where(u >= 0, u, slope * u) + zeta`` after ``x * s + t`` and the
 * residual add, op by op, so the results are bit-equal. ``period`` < C reads a residual of width period repeated
 * along the channels (BinaryMLP's ``x.repeat``). out may alias y. */

/* u >= 0 ? u : a as a bit select (no branch): compilers vectorize it, where a float ?: with the multiply in one arm
 * stays a mispredicted branch per element under the default trapping-math (measured 19x slower on random data) */
static inline float rprelu_select(float u, float a) {
    uint32_t ub, ab, m;
    float v;
    memcpy(&ub, &u, 4), memcpy(&ab, &a, 4);
    m = (uint32_t)0 - (uint32_t)(u >= 0.0f);
    ub = (ub & m) | (ab & ~m);
    memcpy(&v, &ub, 4);
    return v;
}

/* one row segment of n channels; the conditions are loop-invariant (the compiler unswitches and vectorizes each
 * variant). y is not restrict: o may alias it. */
static void rprelu_row(const float *y, const float *restrict as, const float *restrict at, const float *restrict r,
                       const float *restrict g, const float *restrict s, const float *restrict z, float *o,
                       Py_ssize_t n, int accumulate) {
    for (Py_ssize_t j = 0; j < n; ++j) {
        float t = y[j];
        float u, w;
        if (as) t = t * as[j] + at[j];
        if (r) t = t + r[j];
        u = t - g[j];
        w = rprelu_select(u, s[j] * u) + z[j];
        o[j] = accumulate ? o[j] + w : w;
    }
}

static PyObject *py_rprelu(PyObject *self, PyObject *args) {
    PyObject *oy, *oas, *oat, *ores, *og, *osl, *oz, *oout;
    Py_ssize_t M, C, P;
    int accumulate;
    bkbuf y, as, at, res, g, sl, z, out;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOnnnOOOOi", &oy, &oas, &oat, &ores, &M, &C, &P, &og, &osl, &oz, &oout,
                          &accumulate))
        return NULL;
    if (M < 0 || C < 0 || P < 1 || P > C || (C > 0 && C % P) || ((oas == Py_None) != (oat == Py_None)))
        return bk_raise(BK_ERR_ARG);
    memset(&y, 0, sizeof(y)), memset(&as, 0, sizeof(as)), memset(&at, 0, sizeof(at)), memset(&res, 0, sizeof(res));
    memset(&g, 0, sizeof(g)), memset(&sl, 0, sizeof(sl)), memset(&z, 0, sizeof(z)), memset(&out, 0, sizeof(out));
    if (bkbuf_get(oy, &y, 0, 0, 4 * (size_t)M * (size_t)C, "y") ||
        bkbuf_get(oas, &as, 0, 1, 4 * (size_t)C, "affine_scale") ||
        bkbuf_get(oat, &at, 0, 1, 4 * (size_t)C, "affine_shift") ||
        bkbuf_get(ores, &res, 0, 1, 4 * (size_t)M * (size_t)P, "res") ||
        bkbuf_get(og, &g, 0, 0, 4 * (size_t)C, "gamma") || bkbuf_get(osl, &sl, 0, 0, 4 * (size_t)C, "slope") ||
        bkbuf_get(oz, &z, 0, 0, 4 * (size_t)C, "zeta") ||
        bkbuf_get(oout, &out, 1, 0, 4 * (size_t)M * (size_t)C, "out")) {
        bkbuf_release(&y), bkbuf_release(&as), bkbuf_release(&at), bkbuf_release(&res), bkbuf_release(&g);
        bkbuf_release(&sl), bkbuf_release(&z), bkbuf_release(&out);
        return NULL;
    }
    {
        const float *py = (const float *)bkbuf_ptr(&y), *pr = (const float *)bkbuf_ptr(&res);
        const float *pas = (const float *)bkbuf_ptr(&as), *pat = (const float *)bkbuf_ptr(&at);
        const float *pg = (const float *)bkbuf_ptr(&g), *ps = (const float *)bkbuf_ptr(&sl);
        const float *pz = (const float *)bkbuf_ptr(&z);
        float *po = (float *)bkbuf_ptr(&out);
        Py_BEGIN_ALLOW_THREADS for (Py_ssize_t i = 0; i < M; ++i) {
            const float *yr = py + i * C;
            float *orow = po + i * C;
            if (pr) {
                const float *rr = pr + i * P;
                for (Py_ssize_t j0 = 0; j0 < C; j0 += P)
                    rprelu_row(yr + j0, pas ? pas + j0 : NULL, pat ? pat + j0 : NULL, rr, pg + j0, ps + j0, pz + j0,
                               orow + j0, P, accumulate);
            } else {
                rprelu_row(yr, pas, pat, NULL, pg, ps, pz, orow, C, accumulate);
            }
        }
        Py_END_ALLOW_THREADS
    }
    bkbuf_release(&y), bkbuf_release(&as), bkbuf_release(&at), bkbuf_release(&res), bkbuf_release(&g);
    bkbuf_release(&sl), bkbuf_release(&z), bkbuf_release(&out);
    Py_RETURN_NONE;
}

/* qk(q, k, B, M, N, d, out, path, threads) and attn_v(levels, v, B, M, N, d, planes, out, path, threads) */
static PyObject *py_qk(PyObject *self, PyObject *args) {
    PyObject *oq, *ok, *oout;
    Py_ssize_t B, M, N, d;
    int path, threads, rc;
    bkbuf q, k, out;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOnnnnOii", &oq, &ok, &B, &M, &N, &d, &oout, &path, &threads)) return NULL;
    if (B < 0 || M < 0 || N < 0 || d < 0) return bk_raise(BK_ERR_ARG);
    if (bkbuf_get(oq, &q, 0, 0, 4 * (size_t)(B * M * d), "q")) return NULL;
    if (bkbuf_get(ok, &k, 0, 0, 4 * (size_t)(B * N * d), "k")) return bkbuf_release(&q), NULL;
    if (bkbuf_get(oout, &out, 1, 0, 4 * (size_t)(B * M * N), "out")) return bkbuf_release(&q), bkbuf_release(&k), NULL;
    Py_BEGIN_ALLOW_THREADS rc = bk_qk_f32((const float *)bkbuf_ptr(&q), (const float *)bkbuf_ptr(&k), (size_t)B,
                                          (size_t)M, (size_t)N, (size_t)d, (int32_t *)bkbuf_ptr(&out), path, threads);
    Py_END_ALLOW_THREADS bkbuf_release(&q), bkbuf_release(&k), bkbuf_release(&out);
    if (rc) return bk_raise(rc);
    Py_RETURN_NONE;
}

static PyObject *py_attn_v(PyObject *self, PyObject *args) {
    PyObject *ol, *ov, *oout;
    Py_ssize_t B, M, N, d;
    int planes, path, threads, rc;
    bkbuf l, v, out;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOnnnniOii", &ol, &ov, &B, &M, &N, &d, &planes, &oout, &path, &threads)) return NULL;
    if (B < 0 || M < 0 || N < 0 || d < 0 || planes < 1) return bk_raise(BK_ERR_ARG);
    if (bkbuf_get(ol, &l, 0, 0, 4 * (size_t)(B * M * N), "levels")) return NULL;
    if (bkbuf_get(ov, &v, 0, 0, 4 * (size_t)(B * N * d), "v")) return bkbuf_release(&l), NULL;
    if (bkbuf_get(oout, &out, 1, 0, 4 * (size_t)(B * M * d), "out")) return bkbuf_release(&l), bkbuf_release(&v), NULL;
    Py_BEGIN_ALLOW_THREADS rc =
        bk_attn_v_f32((const float *)bkbuf_ptr(&l), (const float *)bkbuf_ptr(&v), (size_t)B, (size_t)M, (size_t)N,
                      (size_t)d, planes, (int32_t *)bkbuf_ptr(&out), path, threads);
    Py_END_ALLOW_THREADS bkbuf_release(&l), bkbuf_release(&v), bkbuf_release(&out);
    if (rc) return bk_raise(rc);
    Py_RETURN_NONE;
}

static PyObject *py_stream(PyObject *self, PyObject *args) {
    PyObject *oa, *ob;
    Py_ssize_t n, reps;
    int path;
    uint64_t r;
    bkbuf a, b;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOnni", &oa, &ob, &n, &reps, &path)) return NULL;
    if (n < 0 || reps < 0) return bk_raise(BK_ERR_ARG);
    if (bkbuf_get(oa, &a, 0, 0, 8 * (size_t)n, "a")) return NULL;
    if (bkbuf_get(ob, &b, 0, 0, 8 * (size_t)n, "b")) return bkbuf_release(&a), NULL;
    if (bk_resolve_path(path) < 0) {
        bkbuf_release(&a), bkbuf_release(&b);
        return bk_raise(bk_resolve_path(path));
    }
    Py_BEGIN_ALLOW_THREADS r = bk_stream_xor_popcount((const uint64_t *)bkbuf_ptr(&a), (const uint64_t *)bkbuf_ptr(&b),
                                                      (size_t)n, (size_t)reps, path);
    Py_END_ALLOW_THREADS bkbuf_release(&a);
    bkbuf_release(&b);
    return PyLong_FromUnsignedLongLong(r);
}

static PyObject *py_stream_variant(PyObject *self, PyObject *args) {
    PyObject *oa, *ob;
    const char *variant;
    Py_ssize_t n, reps;
    uint64_t r;
    int ok;
    bkbuf a, b;
    (void)self;
    if (!PyArg_ParseTuple(args, "sOOnn", &variant, &oa, &ob, &n, &reps)) return NULL;
    if (n < 0 || reps < 0) return bk_raise(BK_ERR_ARG);
    if (bkbuf_get(oa, &a, 0, 0, 8 * (size_t)n, "a")) return NULL;
    if (bkbuf_get(ob, &b, 0, 0, 8 * (size_t)n, "b")) return bkbuf_release(&a), NULL;
    Py_BEGIN_ALLOW_THREADS r = bk_stream_variant(variant, (const uint64_t *)bkbuf_ptr(&a),
                                                 (const uint64_t *)bkbuf_ptr(&b), (size_t)n, (size_t)reps, &ok);
    Py_END_ALLOW_THREADS bkbuf_release(&a);
    bkbuf_release(&b);
    if (!ok) return bk_raise(BK_ERR_UNSUPPORTED);
    return PyLong_FromUnsignedLongLong(r);
}

/* profile_enable(on): bk_profile_enable; profile_read() -> the BK_PROF_SLOTS seconds (this thread) */
static PyObject *py_profile_enable(PyObject *self, PyObject *args) {
    int on;
    (void)self;
    if (!PyArg_ParseTuple(args, "p", &on)) return NULL;
    bk_profile_enable(on);
    Py_RETURN_NONE;
}

static PyObject *py_profile_read(PyObject *self, PyObject *noargs) {
    double v[BK_PROF_SLOTS];
    PyObject *t;
    int i;
    (void)self, (void)noargs;
    bk_profile_read(v);
    t = PyTuple_New(BK_PROF_SLOTS);
    if (!t) return NULL;
    for (i = 0; i < BK_PROF_SLOTS; ++i) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (!f) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, f);
    }
    return t;
}

/* transformer(x, B, L, table, f, w, taps, path): bk_transformer_f32 on x (B L, d) float32 in place, the layers given
 * by the flat description of bk_tlayers_from_table (table int64, f float32, w uint64 blobs); taps None or a float32
 * buffer of bk_tlayer_tap_floats values */
static PyObject *py_transformer_fields(PyObject *self, PyObject *noargs) {
    (void)self, (void)noargs;
    return Py_BuildValue("(iiiiiii)", (int)BK_TL_FIELDS, (int)BK_TL_LIN, (int)BK_LIN_FIELDS, (int)BK_MS_FIELDS,
                         (int)BK_GC_FIELDS, (int)BK_GC_FC1, (int)BK_CV_FIELDS);
}

static PyObject *py_transformer(PyObject *self, PyObject *args) {
    PyObject *ox, *otab, *of, *ow, *otaps;
    Py_ssize_t B, L;
    int path, rc;
    size_t n_layers = 0, max_layers;
    bk_tlayer *layers = NULL;
    bkbuf x, tab, f, w, taps;
    (void)self;
    if (!PyArg_ParseTuple(args, "OnnOOOOi", &ox, &B, &L, &otab, &of, &ow, &otaps, &path)) return NULL;
    if (B < 0 || L < 1) return bk_raise(BK_ERR_ARG);
    memset(&x, 0, sizeof(x)), memset(&tab, 0, sizeof(tab)), memset(&f, 0, sizeof(f)), memset(&w, 0, sizeof(w));
    memset(&taps, 0, sizeof(taps));
    if (bkbuf_get(otab, &tab, 0, 0, 16, "table") || bkbuf_get(of, &f, 0, 0, 0, "f") || bkbuf_get(ow, &w, 0, 0, 0, "w"))
        goto fail;
    max_layers = (size_t)tab.view.len / 8 / BK_TL_FIELDS;
    layers = (bk_tlayer *)malloc((max_layers + 1) * sizeof(bk_tlayer));
    if (!layers) {
        PyErr_NoMemory();
        goto fail;
    }
    rc = bk_tlayers_from_table((const int64_t *)tab.view.buf, (size_t)tab.view.len / 8, (const float *)f.view.buf,
                               (size_t)f.view.len / 4, (const uint64_t *)w.view.buf, (size_t)w.view.len / 8, layers,
                               max_layers, &n_layers);
    if (rc) {
        bk_raise(rc);
        goto fail;
    }
    if (bkbuf_get(ox, &x, 1, 0, 4 * (size_t)(B * L) * (n_layers ? layers[0].d : 0), "x") ||
        bkbuf_get(otaps, &taps, 1, 1, 4 * bk_tlayer_tap_floats(layers, n_layers, (size_t)(B * L)), "taps"))
        goto fail;
    Py_BEGIN_ALLOW_THREADS rc = bk_transformer_f32(layers, n_layers, (float *)x.view.buf, (size_t)B, (size_t)L,
                                                   (float *)bkbuf_ptr(&taps), path);
    Py_END_ALLOW_THREADS if (rc) {
        bk_raise(rc);
        goto fail;
    }
    free(layers);
    bkbuf_release(&x), bkbuf_release(&tab), bkbuf_release(&f), bkbuf_release(&w), bkbuf_release(&taps);
    Py_RETURN_NONE;
fail:
    free(layers);
    bkbuf_release(&x), bkbuf_release(&tab), bkbuf_release(&f), bkbuf_release(&w), bkbuf_release(&taps);
    return NULL;
}

/* msmha(x, B, table, f, w, taps, path) / msgdc(...): bk_msmha_f32 / bk_msgdc_f32 on x (B H W, d) float32 in place,
 * the blocks from their flat description (bk_msmha_from_table / bk_msgdc_from_table). One binding written once:
 * NAME selects the C functions, TYPE the block struct, FIELDS its table width, DMEMBER the path to its width d. */
#define STAGE_BINDING(NAME, TYPE, FIELDS, DMEMBER) \
static PyObject *py_##NAME(PyObject *self, PyObject *args) {                                                           \
    PyObject *ox, *otab, *of, *ow, *otaps;                                                                             \
    Py_ssize_t B;                                                                                                      \
    int path, rc;                                                                                                      \
    size_t n_blocks = 0, max_blocks;                                                                                   \
    TYPE *blocks = NULL;                                                                                               \
    bkbuf x, tab, f, w, taps;                                                                                          \
    (void)self;                                                                                                        \
    if (!PyArg_ParseTuple(args, "OnOOOOi", &ox, &B, &otab, &of, &ow, &otaps, &path)) return NULL;                      \
    if (B < 0) return bk_raise(BK_ERR_ARG);                                                                            \
    memset(&x, 0, sizeof(x)), memset(&tab, 0, sizeof(tab)), memset(&f, 0, sizeof(f)), memset(&w, 0, sizeof(w));        \
    memset(&taps, 0, sizeof(taps));                                                                                    \
    if (bkbuf_get(otab, &tab, 0, 0, 16, "table") || bkbuf_get(of, &f, 0, 0, 0, "f") || bkbuf_get(ow, &w, 0, 0, 0, "w")) \
        goto fail;                                                                                                     \
    max_blocks = (size_t)tab.view.len / 8 / FIELDS;                                                                    \
    blocks = (TYPE *)malloc((max_blocks + 1) * sizeof(TYPE));                                                          \
    if (!blocks) {                                                                                                     \
        PyErr_NoMemory();                                                                                              \
        goto fail;                                                                                                     \
    }                                                                                                                  \
    rc = bk_##NAME##_from_table((const int64_t *)tab.view.buf, (size_t)tab.view.len / 8, (const float *)f.view.buf,    \
                             (size_t)f.view.len / 4, (const uint64_t *)w.view.buf, (size_t)w.view.len / 8, blocks,     \
                             max_blocks, &n_blocks);                                                                   \
    if (rc) {                                                                                                          \
        bk_raise(rc);                                                                                                  \
        goto fail;                                                                                                     \
    }                                                                                                                  \
    if (bkbuf_get(ox, &x, 1, 0, n_blocks ? 4 * (size_t)B * blocks[0].H * blocks[0].W * blocks[0].DMEMBER : 0, "x") ||  \
        bkbuf_get(otaps, &taps, 1, 1, 4 * bk_##NAME##_tap_floats(blocks, n_blocks, (size_t)B), "taps"))                \
        goto fail;                                                                                                     \
    Py_BEGIN_ALLOW_THREADS rc =                                                                                        \
        bk_##NAME##_f32(blocks, n_blocks, (float *)x.view.buf, (size_t)B, (float *)bkbuf_ptr(&taps), path);            \
    Py_END_ALLOW_THREADS if (rc) {                                                                                     \
        bk_raise(rc);                                                                                                  \
        goto fail;                                                                                                     \
    }                                                                                                                  \
    free(blocks);                                                                                                      \
    bkbuf_release(&x), bkbuf_release(&tab), bkbuf_release(&f), bkbuf_release(&w), bkbuf_release(&taps);                \
    Py_RETURN_NONE;                                                                                                    \
fail:                                                                                                                  \
    free(blocks);                                                                                                      \
    bkbuf_release(&x), bkbuf_release(&tab), bkbuf_release(&f), bkbuf_release(&w), bkbuf_release(&taps);                \
    return NULL;                                                                                                       \
}

STAGE_BINDING(msmha, bk_msmha, BK_MS_FIELDS, t.d)
STAGE_BINDING(msgdc, bk_msgdc, BK_GC_FIELDS, d)
#undef STAGE_BINDING

/* ddim_decode(x, z, M, N, S, temb, coef, clip, table, f, w, dtable, df, taps, path): bk_ddim_decode_f32 on x
 * (M N, 6) float32 in place (x_T in, x0 out), z (M N, feat), temb (S, time_dim), coef (S, 4), clip None or 6
 * float32 bounds; the trunk from the flat
 * description of bk_tlayers_from_table, the real parts from bk_decoder_from_table (dtable int64, df float32);
 * taps None or S bk_tlayer_tap_floats values */
static PyObject *py_ddim_decode(PyObject *self, PyObject *args) {
    PyObject *ox, *oz, *otemb, *ocoef, *oclip, *otab, *of, *ow, *odtab, *odf, *otaps;
    Py_ssize_t M, N, S;
    int path, rc;
    size_t n_layers = 0, max_layers, T;
    bk_tlayer *layers = NULL;
    bk_decoder dec;
    bkbuf x, z, temb, coef, clip, tab, f, w, dtab, df, taps;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOnnnOOOOOOOOOi", &ox, &oz, &M, &N, &S, &otemb, &ocoef, &oclip, &otab, &of, &ow,
                          &odtab, &odf, &otaps, &path))
        return NULL;
    if (M < 0 || N < 1 || S < 0) return bk_raise(BK_ERR_ARG);
    T = (size_t)(M * N);
    memset(&x, 0, sizeof(x)), memset(&z, 0, sizeof(z)), memset(&temb, 0, sizeof(temb));
    memset(&coef, 0, sizeof(coef)), memset(&tab, 0, sizeof(tab)), memset(&f, 0, sizeof(f));
    memset(&w, 0, sizeof(w)), memset(&dtab, 0, sizeof(dtab)), memset(&df, 0, sizeof(df));
    memset(&taps, 0, sizeof(taps)), memset(&clip, 0, sizeof(clip));
    if (bkbuf_get(otab, &tab, 0, 0, 16, "table") || bkbuf_get(of, &f, 0, 0, 0, "f") ||
        bkbuf_get(ow, &w, 0, 0, 0, "w") || bkbuf_get(odtab, &dtab, 0, 0, 8, "dtable") ||
        bkbuf_get(odf, &df, 0, 0, 0, "df"))
        goto fail;
    max_layers = (size_t)tab.view.len / 8 / BK_TL_FIELDS;
    layers = (bk_tlayer *)malloc((max_layers + 1) * sizeof(bk_tlayer));
    if (!layers) {
        PyErr_NoMemory();
        goto fail;
    }
    rc = bk_tlayers_from_table((const int64_t *)tab.view.buf, (size_t)tab.view.len / 8, (const float *)f.view.buf,
                               (size_t)f.view.len / 4, (const uint64_t *)w.view.buf, (size_t)w.view.len / 8, layers,
                               max_layers, &n_layers);
    if (!rc)
        rc = bk_decoder_from_table((const int64_t *)dtab.view.buf, (size_t)dtab.view.len / 8,
                                   (const float *)df.view.buf, (size_t)df.view.len / 4, layers, n_layers, &dec);
    if (rc) {
        bk_raise(rc);
        goto fail;
    }
    if (bkbuf_get(ox, &x, 1, 0, 4 * T * 6, "x") || bkbuf_get(oz, &z, 0, 0, 4 * T * dec.feat, "z") ||
        bkbuf_get(otemb, &temb, 0, 0, 4 * (size_t)S * dec.time_dim, "temb") ||
        bkbuf_get(ocoef, &coef, 0, 0, 4 * (size_t)S * 4, "coef") || bkbuf_get(oclip, &clip, 0, 1, 4 * 6, "clip") ||
        bkbuf_get(otaps, &taps, 1, 1, 4 * (size_t)S * bk_tlayer_tap_floats(layers, n_layers, T), "taps"))
        goto fail;
    Py_BEGIN_ALLOW_THREADS rc = bk_ddim_decode_f32(&dec, (const float *)z.view.buf, (float *)x.view.buf, (size_t)M,
                                                   (size_t)N, (size_t)S, (const float *)temb.view.buf,
                                                   (const float *)coef.view.buf, (const float *)bkbuf_ptr(&clip),
                                                   (float *)bkbuf_ptr(&taps), path);
    Py_END_ALLOW_THREADS if (rc) {
        bk_raise(rc);
        goto fail;
    }
    free(layers);
    bkbuf_release(&x), bkbuf_release(&z), bkbuf_release(&temb), bkbuf_release(&coef), bkbuf_release(&tab);
    bkbuf_release(&f), bkbuf_release(&w), bkbuf_release(&dtab), bkbuf_release(&df), bkbuf_release(&taps);
    bkbuf_release(&clip);
    Py_RETURN_NONE;
fail:
    free(layers);
    bkbuf_release(&x), bkbuf_release(&z), bkbuf_release(&temb), bkbuf_release(&coef), bkbuf_release(&tab);
    bkbuf_release(&f), bkbuf_release(&w), bkbuf_release(&dtab), bkbuf_release(&df), bkbuf_release(&taps);
    bkbuf_release(&clip);
    return NULL;
}

static PyObject *py_decoder_fields(PyObject *self, PyObject *noargs) {
    (void)self, (void)noargs;
    return PyLong_FromLong((long)BK_DEC_FIELDS);
}

static PyMethodDef bk_methods[] = {
    {"stream_variant", py_stream_variant, METH_VARARGS, "a named XOR + popcount + ADD stream variant"},
    {"profile_enable", py_profile_enable, METH_VARARGS, "profile_enable(on): start (zeroed) / stop the call profile"},
    {"profile_read", py_profile_read, METH_NOARGS, "profile_read() -> seconds per profile slot (this thread)"},
    {"path_info", py_path_info, METH_VARARGS, "path_info(path) -> (name, compiled, supported)"},
    {"best_path", py_best_path, METH_NOARGS, "best_path() -> best path id this CPU supports"},
    {"resolve_path", py_resolve_path, METH_VARARGS, "resolve_path(path) -> path id or negative error code"},
    {"pack_rows", py_pack_rows, METH_VARARGS, "pack float32 rows into sign bits"},
    {"pack_levels", py_pack_levels, METH_VARARGS, "pack integer levels into {0,1} planes"},
    {"pack_panels_f32", py_pack_panels_f32, METH_VARARGS, "pack float32 rows into weight panels"},
    {"pack_panels", py_pack_panels, METH_VARARGS, "reorder packed rows into weight panels"},
    {"pack_conv_weights", py_pack_conv_weights, METH_VARARGS, "pack conv weights into per-group panels"},
    {"thresholds", py_thresholds, METH_VARARGS, "exact integer thresholds of an affine output transform"},
    {"gemm", py_gemm, METH_VARARGS, "binary GEMM with fused output transform"},
    {"conv2d", py_conv2d, METH_VARARGS, "binary grouped / dilated conv2d"},
    {"linear", py_linear, METH_VARARGS, "pack real rows and run the binary GEMM with its output transform"},
    {"qk", py_qk, METH_VARARGS, "batched binary Q K^T"},
    {"attn_v", py_attn_v, METH_VARARGS, "batched quantised attention times binary values"},
    {"stream", py_stream, METH_VARARGS, "XOR + popcount + ADD stream (peak measurement)"},
    {"rprelu", py_rprelu, METH_VARARGS, "residual add + RPReLU (+ accumulate) in one pass"},
    {"transformer", py_transformer, METH_VARARGS, "whole binary transformer encoder layers in one call"},
    {"transformer_fields", py_transformer_fields, METH_NOARGS, "the flat description layouts"},
    {"msmha", py_msmha, METH_VARARGS, "whole BHViT MSMHA blocks in one call"},
    {"msgdc", py_msgdc, METH_VARARGS, "whole BHViT MSGDC blocks in one call"},
    {"ddim_decode", py_ddim_decode, METH_VARARGS, "the students' whole DDIM decode in one call"},
    {"decoder_fields", py_decoder_fields, METH_NOARGS, "the number of fields of the decoder's flat description"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef bk_module = {PyModuleDef_HEAD_INIT, "_bitkernels",
                                       "CPython binding of the packed 1-bit kernel core (see csrc/bitkernels.h).", -1,
                                       bk_methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__bitkernels(void) { return PyModule_Create(&bk_module); }
