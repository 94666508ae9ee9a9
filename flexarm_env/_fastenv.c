/*
 * flexarm_env._fastenv: an optional C fast path for the single-environment step of FlexLink-v0.
 *
 * The physics of a step is already compiled (numba's cfunc core.env_step_c); what dominates the
 * pure-Python FlexLinkEnv.step is interpreter overhead around it: argument checks, building the
 * 17-key info dict, two small array copies and the observation copy. A Stepper does exactly the
 * same work in C for the common action type (an ndarray of shape (1,), float32 or float64) and
 * hands every other input to the Python implementation (slow_step), which validates it and
 * either raises or steps. The results must be indistinguishable from the Python path: same
 * values, same dict key order, same value types.
 *
 * A Stepper holds references to the env's own buffers (cfg, work, obs); it stays valid as long
 * as the env keeps using those same arrays (it does: reset writes into them in place).
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

/* int64 env_step_c(double *cfg, int64 ncfg, double *work, int64 rows, int64 width,
 *                  float *obs, int64 obs_dim); < 0 if the action is not finite (state unchanged) */
typedef int64_t (*step_kernel_fn)(double *, int64_t, double *, int64_t, int64_t, float *, int64_t);

static const char NEEDS_RESET_MSG[] =
    "call reset() before step() (the episode has not started or has terminated)";

/* The info keys that are not floats, in the order InfoBuilder inserts them after the floats.
 * Interned once at import so dict insertion finds their cached hash. */
enum { K_Q, K_Q_DOT, K_SATURATED, K_DIVERGED, K_REASON, N_FIXED_KEYS };
static const char *const FIXED_KEY_NAMES[N_FIXED_KEYS] = {
    "q", "q_dot", "saturated", "diverged", "termination_reason",
};
static PyObject *fixed_keys[N_FIXED_KEYS];

/* the builtin float64/float32 descriptors, looked up once (they are static singletons) */
static PyArray_Descr *descr_f64, *descr_f32;

typedef struct {
    PyObject_HEAD
    step_kernel_fn kernel;
    PyArrayObject *cfg;     /* float64 (ncfg,), read only by the kernel */
    PyArrayObject *work;    /* float64, the width values of one env (state, action, aux outputs),
                             * shape (width, 1) or (1, width); "column" below = index into them */
    PyArrayObject *obs;     /* float32 (1, obs_dim) */
    PyObject *float_keys;   /* tuple of interned str, parallel to float_cols */
    PyObject *reasons;      /* tuple: termination code -> None | str */
    PyObject *slow_step;    /* the Python step, for every action the fast path does not take */
    PyObject *info_template; /* dict with all info keys in order (values None), see build_info */
    Py_ssize_t *float_cols; /* work columns of the float keys */
    Py_ssize_t n_float;
    Py_ssize_t reward_index; /* index of "reward" in float_keys: the returned reward is that float */
    Py_ssize_t n_modes;     /* modal coordinates in q and q_dot (the simulated plant's) */
    Py_ssize_t col_action;
    Py_ssize_t term_col;
    Py_ssize_t sat_col;
    int needs_reset;
} Stepper;

/* ------------------------------------------------------------------------------- constructor */

/* An array the kernel may address through a raw pointer: exact dtype, native byte order,
 * aligned and C-contiguous (the kernel assumes a dense row-major layout). */
static int
check_buffer(PyArrayObject *arr, const char *name, int typenum, int ndim, int writeable,
             int one_env_either_axis)
{
    if (PyArray_TYPE(arr) != typenum || !PyArray_ISNOTSWAPPED(arr)) {
        PyErr_Format(PyExc_TypeError, "%s must have dtype %s (native byte order)", name,
                     typenum == NPY_FLOAT64 ? "float64" : "float32");
        return -1;
    }
    if (PyArray_NDIM(arr) != ndim) {
        PyErr_Format(PyExc_ValueError, "%s must be %d-dimensional, got %d dimensions", name, ndim,
                     PyArray_NDIM(arr));
        return -1;
    }
    /* a batch of one env: obs is (envs, obs_dim) = (1, D); work is (rows, envs) = (W, 1) in the
     * current core, (1, W) in the earlier one. Contiguous, both put the W values of the env in
     * a row, which is all the kernel and this module rely on. */
    if (ndim == 2 && PyArray_DIM(arr, 0) != 1 && !(one_env_either_axis && PyArray_DIM(arr, 1) == 1)) {
        PyErr_Format(PyExc_ValueError, "%s must hold exactly one env, got shape (%zd, %zd)", name,
                     (Py_ssize_t)PyArray_DIM(arr, 0), (Py_ssize_t)PyArray_DIM(arr, 1));
        return -1;
    }
    if (PyArray_SIZE(arr) < 1) {
        PyErr_Format(PyExc_ValueError, "%s must not be empty", name);
        return -1;
    }
    if (!PyArray_IS_C_CONTIGUOUS(arr) || !PyArray_ISALIGNED(arr)) {
        PyErr_Format(PyExc_ValueError, "%s must be C-contiguous and aligned", name);
        return -1;
    }
    if (writeable && !PyArray_ISWRITEABLE(arr)) {
        PyErr_Format(PyExc_ValueError, "%s must be writeable", name);
        return -1;
    }
    return 0;
}

static int
check_column(Py_ssize_t col, Py_ssize_t width, const char *name)
{
    if (col < 0 || col >= width) {
        PyErr_Format(PyExc_ValueError, "%s=%zd is outside the work row [0, %zd)", name, col, width);
        return -1;
    }
    return 0;
}

static void Stepper_dealloc(Stepper *self);

static PyObject *
Stepper_new(PyTypeObject *type, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {
        "kernel_address", "cfg", "work", "obs", "n_modes", "col_action", "float_cols",
        "float_keys", "term_col", "sat_col", "termination_reasons", "slow_step", "needs_reset",
        NULL,
    };
    PyObject *address, *float_cols, *float_keys, *reasons, *slow_step;
    PyArrayObject *cfg, *work, *obs;
    Py_ssize_t n_modes, col_action, term_col, sat_col;
    int needs_reset = 1;

    if (!PyArg_ParseTupleAndKeywords(args, kwds, "O!O!O!O!nnO!O!nnO!O|p:Stepper", kwlist,
                                     &PyLong_Type, &address, &PyArray_Type, &cfg,
                                     &PyArray_Type, &work, &PyArray_Type, &obs, &n_modes,
                                     &col_action, &PyTuple_Type, &float_cols, &PyTuple_Type,
                                     &float_keys, &term_col, &sat_col, &PyTuple_Type, &reasons,
                                     &slow_step, &needs_reset))
        return NULL;

    /* via uintptr_t: C has no direct conversion between object and function pointers */
    uintptr_t kernel = (uintptr_t)PyLong_AsVoidPtr(address);
    if (kernel == 0) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "kernel_address must not be 0");
        return NULL;
    }
    if (check_buffer(cfg, "cfg", NPY_FLOAT64, 1, 0, 0) < 0 ||
        check_buffer(work, "work", NPY_FLOAT64, 2, 1, 1) < 0 ||
        check_buffer(obs, "obs", NPY_FLOAT32, 2, 1, 0) < 0)
        return NULL;
    Py_ssize_t width = (Py_ssize_t)PyArray_SIZE(work);
    if (n_modes < 1 || 2 * n_modes + 2 > width) {
        PyErr_Format(PyExc_ValueError, "n_modes=%zd does not fit a work row of width %zd", n_modes,
                     width);
        return NULL;
    }
    if (check_column(col_action, width, "col_action") < 0 ||
        check_column(term_col, width, "term_col") < 0 ||
        check_column(sat_col, width, "sat_col") < 0)
        return NULL;
    Py_ssize_t n_float = PyTuple_GET_SIZE(float_cols);
    if (PyTuple_GET_SIZE(float_keys) != n_float) {
        PyErr_Format(PyExc_ValueError, "float_cols has %zd entries but float_keys has %zd", n_float,
                     PyTuple_GET_SIZE(float_keys));
        return NULL;
    }
    if (PyTuple_GET_SIZE(reasons) < 1) {
        PyErr_SetString(PyExc_ValueError, "termination_reasons must not be empty");
        return NULL;
    }
    for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(reasons); i++) {
        PyObject *r = PyTuple_GET_ITEM(reasons, i);
        if (r != Py_None && !PyUnicode_Check(r)) {
            PyErr_Format(PyExc_TypeError, "termination_reasons[%zd] must be None or a str, got %R",
                         i, r);
            return NULL;
        }
    }
    if (!PyCallable_Check(slow_step)) {
        PyErr_SetString(PyExc_TypeError, "slow_step must be callable");
        return NULL;
    }

    Stepper *self = (Stepper *)type->tp_alloc(type, 0);
    if (self == NULL)
        return NULL;
    /* tp_alloc zero-fills, so from here on Stepper_dealloc can clean up a half-built object */
    self->kernel = (step_kernel_fn)kernel;
    self->cfg = (PyArrayObject *)Py_NewRef(cfg);
    self->work = (PyArrayObject *)Py_NewRef(work);
    self->obs = (PyArrayObject *)Py_NewRef(obs);
    self->reasons = Py_NewRef(reasons);
    self->slow_step = Py_NewRef(slow_step);
    self->n_float = n_float;
    self->n_modes = n_modes;
    self->col_action = col_action;
    self->term_col = term_col;
    self->sat_col = sat_col;
    self->needs_reset = needs_reset;
    self->reward_index = -1;

    self->float_cols = PyMem_New(Py_ssize_t, n_float > 0 ? n_float : 1);
    self->float_keys = PyTuple_New(n_float);
    self->info_template = PyDict_New();
    if (self->float_cols == NULL || self->float_keys == NULL || self->info_template == NULL) {
        if (!PyErr_Occurred())
            PyErr_NoMemory();
        goto fail;
    }
    for (Py_ssize_t i = 0; i < n_float; i++) {
        PyObject *col = PyTuple_GET_ITEM(float_cols, i);
        PyObject *key = PyTuple_GET_ITEM(float_keys, i);
        if (!PyLong_Check(col)) {
            PyErr_Format(PyExc_TypeError, "float_cols[%zd] must be an int, got %R", i, col);
            goto fail;
        }
        self->float_cols[i] = PyLong_AsSsize_t(col);
        if (self->float_cols[i] == -1 && PyErr_Occurred())
            goto fail;
        if (check_column(self->float_cols[i], width, "a float column") < 0)
            goto fail;
        if (!PyUnicode_CheckExact(key)) {
            PyErr_Format(PyExc_TypeError, "float_keys[%zd] must be a str, got %R", i, key);
            goto fail;
        }
        Py_INCREF(key);
        PyUnicode_InternInPlace(&key); /* may swap key for the canonical interned object */
        PyTuple_SET_ITEM(self->float_keys, i, key);
        if (PyUnicode_CompareWithASCIIString(key, "reward") == 0)
            self->reward_index = i;
        if (PyDict_SetItem(self->info_template, key, Py_None) < 0)
            goto fail;
    }
    if (self->reward_index < 0) {
        PyErr_SetString(PyExc_ValueError, "float_keys must contain \"reward\" (the step's reward)");
        goto fail;
    }
    for (int k = 0; k < N_FIXED_KEYS; k++)
        if (PyDict_SetItem(self->info_template, fixed_keys[k], Py_None) < 0)
            goto fail;
    /* a repeated key would silently give a shorter info dict than the Python path */
    if (PyDict_GET_SIZE(self->info_template) != n_float + N_FIXED_KEYS) {
        PyErr_SetString(PyExc_ValueError, "the info keys must be distinct (float_keys repeat a key "
                                          "or use one of q, q_dot, saturated, diverged, "
                                          "termination_reason)");
        goto fail;
    }
    return (PyObject *)self;

fail:
    Py_DECREF(self);
    return NULL;
}

/* ---------------------------------------------------------------------------------- GC */

/* The usual wiring makes a cycle: env.__dict__["step"] -> Stepper.step -> Stepper ->
 * slow_step (a bound method of env) -> env. Supporting GC lets a dropped env be collected.
 * slow_step is the only member that can close a cycle (the others are arrays, tuples of str or
 * None and a dict of str -> None), so it is the only one tp_clear drops: a Stepper reached by
 * other garbage while its cycle is being broken keeps working on the fast path. */
static int
Stepper_traverse(Stepper *self, visitproc visit, void *arg)
{
    Py_VISIT(self->slow_step);
    return 0;
}

static int
Stepper_clear(Stepper *self)
{
    Py_CLEAR(self->slow_step);
    return 0;
}

static void
Stepper_dealloc(Stepper *self)
{
    PyObject_GC_UnTrack(self);
    Py_CLEAR(self->slow_step);
    Py_CLEAR(self->cfg);
    Py_CLEAR(self->work);
    Py_CLEAR(self->obs);
    Py_CLEAR(self->float_keys);
    Py_CLEAR(self->reasons);
    Py_CLEAR(self->info_template);
    PyMem_Free(self->float_cols);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* ---------------------------------------------------------------------------------- step */

/* The action value if obj takes the fast path: exactly an ndarray (subclasses may override
 * indexing) of shape (1,), float32 or float64 in native byte order. Everything else, including
 * other float dtypes that the Python step also accepts, goes to slow_step, whose own checks and
 * conversions then define the behaviour. */
static int
fast_action(PyObject *obj, double *value)
{
    if (!PyArray_CheckExact(obj))
        return 0;
    PyArrayObject *arr = (PyArrayObject *)obj;
    if (PyArray_NDIM(arr) != 1 || PyArray_DIM(arr, 0) != 1 || !PyArray_ISNOTSWAPPED(arr))
        return 0;
    const char *data = PyArray_BYTES(arr);
    /* memcpy: the array may be an unaligned view */
    switch (PyArray_TYPE(arr)) {
    case NPY_FLOAT64: {
        double v;
        memcpy(&v, data, sizeof v);
        *value = v;
        return 1;
    }
    case NPY_FLOAT32: {
        float v;
        memcpy(&v, data, sizeof v);
        *value = (double)v; /* exact, as numpy's float32 -> float64 assignment */
        return 1;
    }
    default:
        return 0;
    }
}

/* A fresh 1-D array holding a copy of n values (never a view of the env's buffers, so a caller
 * may keep or mutate it). */
static PyObject *
copy_array(const void *src, npy_intp n, PyArray_Descr *descr)
{
    Py_INCREF(descr); /* PyArray_NewFromDescr steals it */
    PyObject *arr = PyArray_NewFromDescr(&PyArray_Type, descr, 1, &n, NULL, NULL, 0, NULL);
    if (arr != NULL)
        memcpy(PyArray_DATA((PyArrayObject *)arr), src, (size_t)n * PyArray_ITEMSIZE((PyArrayObject *)arr));
    return arr;
}

/* Insert and drop our reference; the dict holds its own. */
static int
set_new(PyObject *dict, PyObject *key, PyObject *value)
{
    if (value == NULL)
        return -1;
    int rc = PyDict_SetItem(dict, key, value);
    Py_DECREF(value);
    return rc;
}

/* The info dict of InfoBuilder for the current work row, plus the reward (a new reference to
 * the same float object as info["reward"], as in the Python step) and the termination code.
 *
 * Copying a template that already holds every key in order, then replacing the values, gives
 * the right key order and avoids growing a fresh dict twice on the way to 17 keys. */
static PyObject *
build_info(Stepper *self, const double *row, PyObject **reward, Py_ssize_t *term)
{
    *reward = NULL;
    PyObject *info = PyDict_Copy(self->info_template);
    if (info == NULL)
        return NULL;
    for (Py_ssize_t i = 0; i < self->n_float; i++) {
        PyObject *v = PyFloat_FromDouble(row[self->float_cols[i]]);
        if (v == NULL)
            goto fail;
        if (i == self->reward_index)
            *reward = Py_NewRef(v);
        if (set_new(info, PyTuple_GET_ITEM(self->float_keys, i), v) < 0)
            goto fail;
    }
    npy_intp n = self->n_modes;
    if (set_new(info, fixed_keys[K_Q], copy_array(row + 1, n, descr_f64)) < 0 ||
        set_new(info, fixed_keys[K_Q_DOT], copy_array(row + n + 2, n, descr_f64)) < 0)
        goto fail;
    if (PyDict_SetItem(info, fixed_keys[K_SATURATED], row[self->sat_col] != 0.0 ? Py_True : Py_False) < 0)
        goto fail;

    /* the kernel stores the code as a float; the Python path maps it with int() then a dict
     * lookup, so anything that is not a known code would be a KeyError there too */
    double code = row[self->term_col];
    Py_ssize_t n_reasons = PyTuple_GET_SIZE(self->reasons);
    if (!(code > -1.0 && code < (double)n_reasons)) {
        PyObject *bad = PyFloat_FromDouble(code);
        if (bad != NULL) {
            PyErr_SetObject(PyExc_KeyError, bad);
            Py_DECREF(bad);
        }
        goto fail;
    }
    *term = (Py_ssize_t)code; /* truncation toward zero, like int() */
    if (PyDict_SetItem(info, fixed_keys[K_DIVERGED], *term != 0 ? Py_True : Py_False) < 0 ||
        PyDict_SetItem(info, fixed_keys[K_REASON], PyTuple_GET_ITEM(self->reasons, *term)) < 0)
        goto fail;
    return info;

fail:
    Py_CLEAR(*reward);
    Py_DECREF(info);
    return NULL;
}

static PyObject *
Stepper_step(Stepper *self, PyObject *action)
{
    if (self->needs_reset) {
        PyErr_SetString(PyExc_RuntimeError, NEEDS_RESET_MSG);
        return NULL;
    }
    double a;
    if (!fast_action(action, &a)) {
        if (self->slow_step == NULL) { /* only after the GC broke the env <-> stepper cycle */
            PyErr_SetString(PyExc_RuntimeError, "the env of this Stepper has been garbage-collected");
            return NULL;
        }
        return PyObject_CallOneArg(self->slow_step, action);
    }

    /* data pointers are re-read every step rather than cached: an ndarray's buffer can be
     * reallocated by resize(refcheck=False) */
    double *row = (double *)PyArray_DATA(self->work);
    float *obs = (float *)PyArray_DATA(self->obs);
    npy_intp obs_dim = PyArray_DIM(self->obs, 1);
    row[self->col_action] = a;
    if (self->kernel((double *)PyArray_DATA(self->cfg), (int64_t)PyArray_SIZE(self->cfg), row, 1,
                     (int64_t)PyArray_SIZE(self->work), obs, (int64_t)obs_dim) < 0) {
        PyErr_Format(PyExc_ValueError, "action must be finite, got %R", action);
        return NULL;
    }

    PyObject *reward, *obs_copy, *result;
    Py_ssize_t term;
    PyObject *info = build_info(self, row, &reward, &term);
    if (info == NULL)
        return NULL;
    /* as in the Python step: the episode is over once the state has diverged, even if
     * reporting it below fails */
    if (term != 0)
        self->needs_reset = 1;
    obs_copy = copy_array(obs, obs_dim, descr_f32);
    if (obs_copy == NULL || (result = PyTuple_New(5)) == NULL) {
        Py_XDECREF(obs_copy);
        Py_DECREF(reward);
        Py_DECREF(info);
        return NULL;
    }
    PyTuple_SET_ITEM(result, 0, obs_copy);
    PyTuple_SET_ITEM(result, 1, reward);
    PyTuple_SET_ITEM(result, 2, Py_NewRef(term != 0 ? Py_True : Py_False));
    PyTuple_SET_ITEM(result, 3, Py_NewRef(Py_False));
    PyTuple_SET_ITEM(result, 4, info);
    return result;
}

static PyObject *
Stepper_reduce(PyObject *Py_UNUSED(self), PyObject *Py_UNUSED(ignored))
{
    /* it holds raw pointers into one process's buffers; the env rebuilds it after unpickling */
    PyErr_SetString(PyExc_TypeError, "cannot pickle a Stepper: drop it and call make_stepper() again");
    return NULL;
}

static PyObject *
Stepper_get_needs_reset(Stepper *self, void *Py_UNUSED(closure))
{
    return PyBool_FromLong(self->needs_reset);
}

static int
Stepper_set_needs_reset(Stepper *self, PyObject *value, void *Py_UNUSED(closure))
{
    if (value == NULL) {
        PyErr_SetString(PyExc_AttributeError, "cannot delete needs_reset");
        return -1;
    }
    int truth = PyObject_IsTrue(value);
    if (truth < 0)
        return -1;
    self->needs_reset = truth;
    return 0;
}

static PyMethodDef Stepper_methods[] = {
    {"step", (PyCFunction)Stepper_step, METH_O,
     "step($self, action, /)\n--\n\n"
     "(obs, reward, terminated, truncated, info), exactly as FlexLinkEnv.step (the Python step)."},
    {"__reduce__", (PyCFunction)Stepper_reduce, METH_NOARGS, NULL},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Stepper_getset[] = {
    {"needs_reset", (getter)Stepper_get_needs_reset, (setter)Stepper_set_needs_reset,
     "True before the first reset and after termination: step() then raises RuntimeError.", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

PyDoc_STRVAR(Stepper_doc,
"Stepper(kernel_address, cfg, work, obs, n_modes, col_action, float_cols, float_keys,\n"
"        term_col, sat_col, termination_reasons, slow_step, needs_reset=True)\n"
"--\n\n"
"The single-env step of FlexLinkEnv in C. Build it with flexarm_env.fastpath.make_stepper(env).\n"
"step(action) takes the fast path for an ndarray of shape (1,) and dtype float32/float64 and\n"
"calls slow_step(action) for anything else.");

static PyTypeObject StepperType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "flexarm_env._fastenv.Stepper",
    .tp_basicsize = sizeof(Stepper),
    .tp_dealloc = (destructor)Stepper_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = Stepper_doc,
    .tp_traverse = (traverseproc)Stepper_traverse,
    .tp_clear = (inquiry)Stepper_clear,
    .tp_methods = Stepper_methods,
    .tp_getset = Stepper_getset,
    .tp_new = Stepper_new,
};

/* -------------------------------------------------------------------------------- module */

static struct PyModuleDef fastenv_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "flexarm_env._fastenv",
    .m_doc = "Optional C fast path for FlexLinkEnv.step (see flexarm_env.fastpath).",
    .m_size = -1,
};

PyMODINIT_FUNC
PyInit__fastenv(void)
{
    import_array();
    for (int k = 0; k < N_FIXED_KEYS; k++) {
        if (fixed_keys[k] == NULL && (fixed_keys[k] = PyUnicode_InternFromString(FIXED_KEY_NAMES[k])) == NULL)
            return NULL;
    }
    if (descr_f64 == NULL && (descr_f64 = PyArray_DescrFromType(NPY_FLOAT64)) == NULL)
        return NULL;
    if (descr_f32 == NULL && (descr_f32 = PyArray_DescrFromType(NPY_FLOAT32)) == NULL)
        return NULL;
    if (PyType_Ready(&StepperType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&fastenv_module);
    if (m == NULL)
        return NULL;
    if (PyModule_AddObjectRef(m, "Stepper", (PyObject *)&StepperType) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
