/*
 * Single-pass range-image projection (the fast path of biloc_core.projection.project).
 *
 * Same semantics as the NumPy reference in biloc_core/projection.py:
 *   depth = |xyz| + 1e-5; u = floor((pi - atan2(y, x)) * W / (2 pi)) clamped to [0, W-1];
 *   v = ring_rows[ring] (ring mode; rings outside the table are dropped) or
 *       floor((up - asin(z / depth)) * H / (up - down)) clamped to [0, H-1] (fov mode; found by comparing z / depth
 *       with the sines of the row boundaries, no asin);
 *   the nearest point wins its pixel (on equal depth the first point in input order);
 *   channels [range, x, y, z, intensity], optionally (c - mean) / std, empty pixels 0, mask 1 where a point landed.
 *
 * gather_f32(src, n, point_step, offsets i32[K], out f32[N*K]): copy K native float32 fields of N records
 * (PointCloud2 points) into a C-contiguous (N, K) array; NumPy's strided copy of 12-byte rows costs ~8 ns a point.
 *
 * project(), called with writable, C-contiguous buffers that the Python wrapper allocates and checks:
 *   project(xyz f32[N*3], intensity f32[N] or None, ring i32[N] or None, ring_rows i32[R] or None,
 *           H, W, up_rad, down_rad, mean f32[5], std f32[5], normalise, image f32[5*H*W] (zeroed),
 *           mask u8[H*W] (zeroed), best_index i32[H*W]) -> number of dropped points
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

/* atan(x) for x >= 0 (Cephes atanf: range reduction at tan(pi/8) and tan(3pi/8), degree-9 odd polynomial;
 * relative error about 1e-7). glibc's atan2f costs ~50 ns here, this ~3 ns. */
static inline float atan_pos(float x) {
    float base = 0.0f, t = x;
    if (x > 2.414213562373095f) {
        base = 1.5707963267948966f;
        t = -1.0f / x;
    } else if (x > 0.4142135623730950f) {
        base = 0.7853981633974483f;
        t = (x - 1.0f) / (x + 1.0f);
    }
    const float z = t * t;
    return base + ((((8.05374449538e-2f * z - 1.38776856032e-1f) * z + 1.99777106478e-1f) * z -
                    3.33329491539e-1f) * z * t + t);
}

/* atan2 with the IEEE signed-zero conventions of libm (atan2(+-0, -x) = +-pi, atan2(+-0, +x) = +-0). */
static inline float fast_atan2f(float y, float x) {
    const float ax = fabsf(x), ay = fabsf(y);
    float a = (ax == 0.0f && ay == 0.0f) ? 0.0f : atan_pos(ay / ax);
    if (signbit(x)) a = 3.14159265358979f - a;
    return signbit(y) ? -a : a;
}

static int get_buffer(PyObject *obj, Py_buffer *view, Py_ssize_t min_bytes, int writable, const char *name) {
    if (obj == Py_None) {
        view->obj = NULL;
        view->buf = NULL;
        view->len = 0;
        return 0;
    }
    if (PyObject_GetBuffer(obj, view, (writable ? PyBUF_WRITABLE : 0) | PyBUF_C_CONTIGUOUS) < 0) return -1;
    if (view->len < min_bytes) {
        PyErr_Format(PyExc_ValueError, "%s: buffer of %zd bytes, expected at least %zd", name, view->len, min_bytes);
        PyBuffer_Release(view);
        view->obj = NULL;
        return -1;
    }
    return 0;
}

static void release(Py_buffer *views, int n) {
    for (int i = 0; i < n; i++)
        if (views[i].obj) PyBuffer_Release(&views[i]);
}

static Py_ssize_t project_kernel(const float *xyz, const float *inten, const int32_t *ring, const int32_t *ring_rows,
                                 Py_ssize_t n_rings, Py_ssize_t n, int h, int w, float up, float down,
                                 const float *mean, const float *std, int normalise, float *image, uint8_t *mask,
                                 int32_t *best, const float *row_sin) {
    const Py_ssize_t hw = (Py_ssize_t)h * w;
    float *best_depth = image; /* channel 0 doubles as the depth buffer until the output pass */
    for (Py_ssize_t p = 0; p < hw; p++) {
        best[p] = -1;
        best_depth[p] = INFINITY;
    }
    const float u_scale = (float)w / (2.0f * (float)M_PI);
    Py_ssize_t dropped = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const float x = xyz[3 * i], y = xyz[3 * i + 1], z = xyz[3 * i + 2];
        const float d = sqrtf(x * x + y * y + z * z) + 1e-5f;
        int u = (int)(((float)M_PI - fast_atan2f(y, x)) * u_scale);
        u = u < 0 ? 0 : (u >= w ? w - 1 : u);
        int v;
        if (ring_rows) {
            const int32_t r = ring[i];
            if (r < 0 || r >= n_rings) {
                dropped++;
                continue;
            }
            v = ring_rows[r];
        } else {
            /* v = floor((up - asin(z / d)) * H / (up - down)), clamped: the number of row boundaries the point lies
             * below. asin is monotonic, so compare sin(pitch) = z / d with the boundaries' sines (binary search). */
            const float sp = z / d;
            /* branch-free lower bound: the answer stays in [lo, lo + n] */
            int lo = 0, n = h - 1;
            while (n > 1) {
                const int half = n / 2;
                lo = row_sin[lo + half - 1] > sp ? lo + half : lo;
                n -= half;
            }
            v = lo + (n == 1 && row_sin[lo] > sp);
        }
        const Py_ssize_t p = (Py_ssize_t)v * w + u;
        if (d < best_depth[p]) {
            best_depth[p] = d;
            best[p] = (int32_t)i;
        }
    }
    for (Py_ssize_t p = 0; p < hw; p++) {
        const int32_t i = best[p];
        if (i < 0) {
            image[p] = 0.0f;
            continue;
        }
        float val[5] = {image[p], xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2], inten ? inten[i] : 0.0f};
        mask[p] = 1;
        for (int c = 0; c < 5; c++) {
            const float out = normalise ? (val[c] - mean[c]) / std[c] : val[c];
            image[c * hw + p] = out;
        }
    }
    return dropped;
}

static PyObject *py_project(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o_xyz, *o_int, *o_ring, *o_rows, *o_mean, *o_std, *o_img, *o_mask, *o_best;
    int h, w, normalise;
    float up, down;
    if (!PyArg_ParseTuple(args, "OOOOiiffOOpOOO", &o_xyz, &o_int, &o_ring, &o_rows, &h, &w, &up, &down, &o_mean,
                          &o_std, &normalise, &o_img, &o_mask, &o_best))
        return NULL;
    if (h <= 0 || w <= 0) {
        PyErr_SetString(PyExc_ValueError, "image size must be positive");
        return NULL;
    }
    Py_buffer v[9];
    memset(v, 0, sizeof(v));
    const Py_ssize_t hw = (Py_ssize_t)h * w;
    if (get_buffer(o_xyz, &v[0], 0, 0, "xyz") < 0) return NULL;
    const Py_ssize_t n = v[0].len / (Py_ssize_t)(3 * sizeof(float));
    if (get_buffer(o_int, &v[1], n * (Py_ssize_t)sizeof(float), 0, "intensity") < 0 ||
        get_buffer(o_ring, &v[2], n * (Py_ssize_t)sizeof(int32_t), 0, "ring") < 0 ||
        get_buffer(o_rows, &v[3], 0, 0, "ring_rows") < 0 ||
        get_buffer(o_mean, &v[4], 5 * sizeof(float), 0, "mean") < 0 ||
        get_buffer(o_std, &v[5], 5 * sizeof(float), 0, "std") < 0 ||
        get_buffer(o_img, &v[6], 5 * hw * (Py_ssize_t)sizeof(float), 1, "image") < 0 ||
        get_buffer(o_mask, &v[7], hw, 1, "mask") < 0 ||
        get_buffer(o_best, &v[8], hw * (Py_ssize_t)sizeof(int32_t), 1, "best_index") < 0) {
        release(v, 9);
        return NULL;
    }
    if (v[3].buf && !v[2].buf) {
        release(v, 9);
        PyErr_SetString(PyExc_ValueError, "ring mode needs ring values");
        return NULL;
    }
    /* fov rows: sin of the pitch at the lower edge of rows 0 .. H-2 (decreasing), computed in double */
    float *row_sin = NULL;
    if (!v[3].buf) {
        row_sin = (float *)PyMem_Malloc((size_t)(h > 1 ? h - 1 : 1) * sizeof(float));
        if (!row_sin) {
            release(v, 9);
            return PyErr_NoMemory();
        }
        for (int k = 1; k < h; k++) {
            double p = (double)up - (double)k * ((double)up - (double)down) / (double)h;
            p = p > M_PI / 2 ? M_PI / 2 : (p < -M_PI / 2 ? -M_PI / 2 : p);
            row_sin[k - 1] = (float)sin(p);
        }
    }
    Py_ssize_t dropped;
    Py_BEGIN_ALLOW_THREADS
    dropped = project_kernel((const float *)v[0].buf, (const float *)v[1].buf, (const int32_t *)v[2].buf,
                             (const int32_t *)v[3].buf, v[3].len / (Py_ssize_t)sizeof(int32_t), n, h, w, up, down,
                             (const float *)v[4].buf, (const float *)v[5].buf, normalise, (float *)v[6].buf,
                             (uint8_t *)v[7].buf, (int32_t *)v[8].buf, row_sin);
    Py_END_ALLOW_THREADS
    PyMem_Free(row_sin);
    release(v, 9);
    return PyLong_FromSsize_t(dropped);
}

static PyObject *py_gather_f32(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o_src, *o_off, *o_out;
    Py_ssize_t n, step;
    if (!PyArg_ParseTuple(args, "OnnOO", &o_src, &n, &step, &o_off, &o_out)) return NULL;
    Py_buffer v[3];
    memset(v, 0, sizeof(v));
    if (n < 0 || step <= 0) {
        PyErr_SetString(PyExc_ValueError, "n must be >= 0 and point_step > 0");
        return NULL;
    }
    if (get_buffer(o_src, &v[0], n * step, 0, "src") < 0 || get_buffer(o_off, &v[1], 0, 0, "offsets") < 0) {
        release(v, 3);
        return NULL;
    }
    const Py_ssize_t k = v[1].len / (Py_ssize_t)sizeof(int32_t);
    const int32_t *off = (const int32_t *)v[1].buf;
    for (Py_ssize_t j = 0; j < k; j++) {
        if (off[j] < 0 || off[j] + 4 > step) {
            release(v, 3);
            PyErr_Format(PyExc_ValueError, "field offset %d does not fit a point of %zd bytes", off[j], step);
            return NULL;
        }
    }
    if (get_buffer(o_out, &v[2], n * k * (Py_ssize_t)sizeof(float), 1, "out") < 0) {
        release(v, 3);
        return NULL;
    }
    const uint8_t *src = (const uint8_t *)v[0].buf;
    float *out = (float *)v[2].buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) {
        const uint8_t *rec = src + i * step;
        for (Py_ssize_t j = 0; j < k; j++) memcpy(&out[i * k + j], rec + off[j], sizeof(float));
    }
    Py_END_ALLOW_THREADS
    release(v, 3);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"gather_f32", py_gather_f32, METH_VARARGS, "Copy native float32 fields of packed records into an (N, K) array."},
    {"project", py_project, METH_VARARGS, "Project points into a range image (see biloc_core/_projection.c)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_projection", "Fast range-image projection.", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__projection(void) { return PyModule_Create(&module); }
