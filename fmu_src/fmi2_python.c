/*
 * fmi2_python.c - the FMI 2.0 co-simulation binary of the project's FMUs (linux64).
 *
 * cosim/build.py compiles this file once per build and ships it in every FMU as
 * binaries/linux64/<modelIdentifier>.so. It runs the FMU's Python slave (a subclass of pythonfmu's
 * Fmi2Slave, in resources/) behind the FMI 2.0 co-simulation interface, in any importer:
 *
 * Which Python
 *   - The process already runs an interpreter (FMPy, libcosimpy, an FMU container under FMPy, the
 *     project's master): Py_IsInitialized, looked up in the process's global scope, says so; that
 *     interpreter runs the slave, every call takes the GIL (PyGILState_Ensure/Release).
 *   - Otherwise the libpython recorded at build time in resources/python.cfg (or in the file that
 *     the environment variable NFBC_FMU_PYTHON names) is loaded with RTLD_GLOBAL (numpy's extension
 *     modules resolve their Python symbols there), checked to be the Python version this file was
 *     compiled for, initialised once per process (isolated configuration, the recorded home, the
 *     recorded site directories added with site.addsitedir, no signal handlers), and its GIL
 *     released. The interpreter is never finalised.
 *   - No Python symbol is linked into this library: every function is reached through a pointer
 *     from dlsym (the table `py` below), so the library always loads; when no usable interpreter,
 *     or no required package (resources/requirements.txt) is found, fmi2Instantiate returns NULL
 *     and the FMI logger gets one line saying what is missing and how to fix it.
 *
 * Calling sequence
 *   Each FMI function has one entry in CALLS: the instance states it may be called in (FMI 2.0,
 *   section 4.2.4). A call in another state returns fmi2Error with a message naming the state and
 *   the states expected, and changes nothing. An exception raised by the slave is logged and
 *   returns fmi2Error; the instance is then in the error state (fmi2Reset, fmi2SetFMUstate,
 *   fmi2FreeInstance and the getters remain). fmi2DoStep returning false (the slave refused the
 *   step, its state unchanged) is fmi2Discard: fmi2Terminated then reads true and
 *   fmi2LastSuccessfulTime the end of the last completed step; the master may stop, or remove the
 *   cause and step again from there (an extension: FMI 2.0 allows only the former).
 *
 * Logging
 *   Messages of status fmi2Warning and above always reach the logger; fmi2OK messages only with
 *   loggingOn (and, after fmi2SetDebugLogging with categories, only those categories). The text is
 *   passed as the logger's format string with every '%' doubled.
 *
 * Process exit
 *   Nothing of this library runs at exit (no destructor, no atexit handler) and no Python object
 *   refers to its code, so the host may dlclose it at any time; the Python runtime stays loaded.
 *
 * Every array the host passes is checked against its length argument (NULL with a nonzero length
 * is refused); every string copied is measured first; every value the slave returns is checked for
 * count and type before it is written to the host's memory.
 *
 * Why one file of about 2000 lines: it is one concern, the FMU's binary, compiled as one
 * translation unit by cosim/fmi_binary.py and shipped as one library, with no Python symbol
 * linked in. Its sections (text buffers; the Python API table reached through dlsym; python.cfg;
 * starting the runtime; the instance, its calling-sequence table and logging; instantiation and
 * the requirements check; the FMI functions by group) share the dlsym'd API table `py` and the
 * Instance struct, which a split would have to declare in headers used by every part; kept
 * static in one file, no symbol but the FMI functions is exported (-fvisibility=hidden).
 */
#define _GNU_SOURCE
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <limits.h>
#include <pthread.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/file.h>
#include <unistd.h>

#include "fmi2Functions.h"

#define CONFIG_FILE "python.cfg"
#define CONFIG_ENV "NFBC_FMU_PYTHON"
#define MAX_TEXT_FILE (1 << 16)      /* python.cfg, requirements.txt, slavemodule.txt */
#define MAX_MD_HEAD (1 << 16)        /* bytes of modelDescription.xml searched for the guid */
#define MAX_MESSAGE (1 << 16)        /* longest log message passed on */
#define MAX_CATEGORIES 256
#define MAX_SITE_DIRS 64
#define MAX_VALUES ((size_t)1 << 24) /* value references per get/set call */
#define INSTANCE_MAGIC 0x4e464249u   /* "NFBI" */
#define STATE_MAGIC 0x4e464253u      /* "NFBS" */

/* ------------------------------------------------------------------------------------------------
 * Text: a growable, NUL-terminated string capped at MAX_MESSAGE (messages, never data)
 * --------------------------------------------------------------------------------------------- */

typedef struct {
    char *text;
    size_t len, cap;
} Text;

static void text_vadd(Text *t, const char *fmt, va_list ap)
{
    va_list copy;
    va_copy(copy, ap);
    int n = vsnprintf(NULL, 0, fmt, copy);
    va_end(copy);
    if (n <= 0 || t->len >= MAX_MESSAGE)
        return;
    size_t want = t->len + (size_t)n + 1;
    if (want > MAX_MESSAGE + 1)
        want = MAX_MESSAGE + 1;
    if (want > t->cap) {
        char *grown = realloc(t->text, want);
        if (!grown)
            return;
        t->text = grown;
        t->cap = want;
    }
    vsnprintf(t->text + t->len, t->cap - t->len, fmt, ap);
    t->len = strlen(t->text);
}

static void text_add(Text *t, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
static void text_add(Text *t, const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    text_vadd(t, fmt, ap);
    va_end(ap);
}

static const char *text_str(const Text *t) { return t->text ? t->text : ""; }

static void text_free(Text *t)
{
    free(t->text);
    t->text = NULL;
    t->len = t->cap = 0;
}

/* Replace every run of whitespace (newlines included) by one space: a message on one line. */
static void one_line(char *s)
{
    char *w = s;
    int space = 0;
    for (const char *r = s; *r; r++) {
        if (*r == '\n' || *r == '\r' || *r == '\t' || *r == ' ') {
            space = 1;
            continue;
        }
        if (space && w != s)
            *w++ = ' ';
        space = 0;
        *w++ = *r;
    }
    *w = '\0';
}

static char *copy_string(const char *s)
{
    if (!s)
        return NULL;
    size_t n = strlen(s);
    char *d = malloc(n + 1);
    if (d)
        memcpy(d, s, n + 1);
    return d;
}

static char *copy_bytes(const char *s, size_t n)
{
    char *d = malloc(n + 1);
    if (d) {
        memcpy(d, s, n);
        d[n] = '\0';
    }
    return d;
}

/* A whole small file as a NUL-terminated string; NULL (errno set) if missing or over `max`. */
static char *read_text_file(const char *path, size_t max, size_t *len_out)
{
    int fd = open(path, O_RDONLY | O_CLOEXEC);
    if (fd < 0)
        return NULL;
    char *buf = malloc(max + 1);
    size_t len = 0;
    if (!buf) {
        close(fd);
        errno = ENOMEM;
        return NULL;
    }
    for (;;) {
        if (len == max) { /* one byte more would not fit: too large */
            char extra;
            ssize_t r = read(fd, &extra, 1);
            if (r != 0) {
                free(buf);
                close(fd);
                errno = r < 0 ? errno : EFBIG;
                return NULL;
            }
            break;
        }
        ssize_t r = read(fd, buf + len, max - len);
        if (r < 0 && errno == EINTR)
            continue;
        if (r < 0) {
            int e = errno;
            free(buf);
            close(fd);
            errno = e;
            return NULL;
        }
        if (r == 0)
            break;
        len += (size_t)r;
    }
    close(fd);
    buf[len] = '\0';
    if (len_out)
        *len_out = len;
    return buf;
}

static char *join_path(const char *dir, const char *name)
{
    Text t = {0};
    text_add(&t, "%s/%s", dir, name);
    return t.text;
}

/* ------------------------------------------------------------------------------------------------
 * The Python C API, reached through pointers only
 * --------------------------------------------------------------------------------------------- */

#define PY_API(X)                                                                                 \
    X(Py_IsInitialized) X(Py_GetVersion) X(Py_IncRef) X(Py_DecRef)                               \
    X(PyGILState_Ensure) X(PyGILState_Release)                                                    \
    X(PyErr_Occurred) X(PyErr_Fetch) X(PyErr_NormalizeException) X(PyErr_Clear)                   \
    X(PyImport_ImportModule) X(PyObject_GetAttrString) X(PyObject_Call) X(PyObject_CallObject)   \
    X(PyObject_Str) X(PyObject_IsTrue) X(PySequence_Size) X(PySequence_GetItem)                   \
    X(PySequence_Contains) X(PyTuple_New) X(PyTuple_SetItem) X(PyDict_New)                        \
    X(PyDict_SetItemString) X(PyList_New) X(PyList_SetItem) X(PyList_Size) X(PyList_GetItem)      \
    X(PyList_Insert) X(PyList_SetSlice) X(PyLong_FromLong) X(PyLong_FromUnsignedLong)             \
    X(PyLong_AsLong) X(PyFloat_FromDouble) X(PyFloat_AsDouble) X(PyBool_FromLong)                 \
    X(PyUnicode_FromString) X(PyUnicode_DecodeFSDefault) X(PyUnicode_AsUTF8AndSize)              \
    X(PyBytes_FromStringAndSize) X(PyBytes_AsStringAndSize)                                      \
    X(PyUnicode_InternFromString) X(PyObject_CallMethodObjArgs)

/* Only to start an interpreter: PyConfig's layout is that of the headers compiled against, so
 * these are used only when the runtime's version is the compiled one. */
#define PY_INIT_API(X)                                                                            \
    X(PyConfig_InitIsolatedConfig) X(PyConfig_SetBytesString) X(PyConfig_Clear)                   \
    X(Py_InitializeFromConfig) X(PyStatus_Exception) X(PyEval_SaveThread)

typedef struct {
#define PY_FIELD(name) __typeof__(name) *name;
    PY_API(PY_FIELD)
    PY_INIT_API(PY_FIELD)
#undef PY_FIELD
    PyObject *none;
} PyApi;

static PyApi py;                     /* valid once `runtime.ready` */
static struct {
    pthread_mutex_t lock;
    int ready;                       /* an interpreter runs and `py` is resolved */
    int owned;                       /* this library started it */
    char *failure;                   /* a start that failed for good (interpreter half-made) */
    char *origin;                    /* which Python, for messages */
    PyThreadState *main_thread;      /* the starting thread's state, kept, never restored */
} runtime = {PTHREAD_MUTEX_INITIALIZER, 0, 0, NULL, NULL, NULL};

static int resolve_symbol(void *handle, const char *name, void **slot, Text *err)
{
    dlerror();
    void *sym = dlsym(handle, name);
    if (!sym) {
        text_add(err, "the Python runtime has no symbol %s", name);
        return 0;
    }
    *slot = sym;
    return 1;
}

static int resolve_api(void *handle, PyApi *api, int with_init, Text *err)
{
#define PY_RESOLVE(name) if (!resolve_symbol(handle, #name, (void **)&api->name, err)) return 0;
    PY_API(PY_RESOLVE)
    if (with_init) {
        PY_INIT_API(PY_RESOLVE)
    }
#undef PY_RESOLVE
    return resolve_symbol(handle, "_Py_NoneStruct", (void **)&api->none, err);
}

/* "3.11.7 (main, ...)" -> 3, 11 */
static int parse_version(const char *v, long *major, long *minor)
{
    char *end;
    if (!v)
        return 0;
    *major = strtol(v, &end, 10);
    if (end == v || *end != '.')
        return 0;
    const char *m = end + 1;
    *minor = strtol(m, &end, 10);
    return end != m;
}

static void decref(PyObject *o)
{
    if (o)
        py.Py_DecRef(o);
}

/* The pending Python exception as "Type: message" (malloc'ed), and the message part alone in
 * *message (malloc'ed, may be NULL). Clears the exception. */
static char *exception_text(char **message)
{
    PyObject *type = NULL, *value = NULL, *tb = NULL;
    py.PyErr_Fetch(&type, &value, &tb);
    if (message)
        *message = NULL;
    if (!type)
        return copy_string("unknown error (no Python exception set)");
    py.PyErr_NormalizeException(&type, &value, &tb);
    Text t = {0};
    const char *tname = "exception";
    PyObject *name = py.PyObject_GetAttrString(type, "__name__");
    Py_ssize_t n = 0;
    const char *s = name ? py.PyUnicode_AsUTF8AndSize(name, &n) : NULL;
    if (s)
        tname = s;
    text_add(&t, "%s", tname);
    py.PyErr_Clear();
    PyObject *str = value ? py.PyObject_Str(value) : NULL;
    const char *msg = str ? py.PyUnicode_AsUTF8AndSize(str, &n) : NULL;
    if (msg && *msg) {
        text_add(&t, ": %s", msg);
        if (message)
            *message = copy_string(msg);
    }
    py.PyErr_Clear();
    decref(str);
    decref(name);
    decref(type);
    decref(value);
    decref(tb);
    if (!t.text)
        return copy_string("exception");
    return t.text;
}

/* ------------------------------------------------------------------------------------------------
 * python.cfg: the interpreter an FMU runs on when its host has none
 * --------------------------------------------------------------------------------------------- */

typedef struct {
    char *path;                      /* the file read */
    char *version;                   /* "3.11" */
    char *executable, *libpython, *home;
    char *site[MAX_SITE_DIRS];
    size_t n_site;
} PyCfg;

static void cfg_free(PyCfg *c)
{
    free(c->path);
    free(c->version);
    free(c->executable);
    free(c->libpython);
    free(c->home);
    for (size_t i = 0; i < c->n_site; i++)
        free(c->site[i]);
    memset(c, 0, sizeof *c);
}

static char *trim(char *s)
{
    while (*s == ' ' || *s == '\t' || *s == '\r')
        s++;
    size_t n = strlen(s);
    while (n > 0 && (s[n - 1] == ' ' || s[n - 1] == '\t' || s[n - 1] == '\r'))
        s[--n] = '\0';
    return s;
}

/* Lines "key = value" (# comments); keys version, executable, libpython, home, site (repeated). */
static int cfg_parse(char *content, PyCfg *c, Text *err)
{
    int lineno = 0;
    for (char *line = content; line; ) {
        char *next = strchr(line, '\n');
        if (next)
            *next++ = '\0';
        lineno++;
        char *s = trim(line);
        line = next;
        if (!*s || *s == '#')
            continue;
        char *eq = strchr(s, '=');
        if (!eq) {
            text_add(err, "%s line %d: expected 'key = value'", c->path, lineno);
            return 0;
        }
        *eq = '\0';
        char *key = trim(s), *value = trim(eq + 1);
        char **slot = NULL;
        if (!strcmp(key, "version")) slot = &c->version;
        else if (!strcmp(key, "executable")) slot = &c->executable;
        else if (!strcmp(key, "libpython")) slot = &c->libpython;
        else if (!strcmp(key, "home")) slot = &c->home;
        else if (!strcmp(key, "site")) {
            if (c->n_site == MAX_SITE_DIRS) {
                text_add(err, "%s line %d: more than %d site directories", c->path, lineno,
                         MAX_SITE_DIRS);
                return 0;
            }
            slot = &c->site[c->n_site++];
        } else {
            text_add(err, "%s line %d: unknown key '%s' (known: version, executable, libpython, "
                     "home, site)", c->path, lineno, key);
            return 0;
        }
        free(*slot);
        *slot = copy_string(value);
        if (!*slot) {
            text_add(err, "out of memory reading %s", c->path);
            return 0;
        }
    }
    if (!c->libpython || !*c->libpython || !c->home || !*c->home) {
        text_add(err, "%s names no %s", c->path, (!c->libpython || !*c->libpython) ? "libpython"
                 : "home");
        return 0;
    }
    return 1;
}

static int cfg_load(const char *resources, PyCfg *c, Text *err)
{
    const char *env = getenv(CONFIG_ENV);
    memset(c, 0, sizeof *c);
    c->path = (env && *env) ? copy_string(env) : join_path(resources, CONFIG_FILE);
    if (!c->path) {
        text_add(err, "out of memory");
        return 0;
    }
    char *content = read_text_file(c->path, MAX_TEXT_FILE, NULL);
    if (!content) {
        text_add(err, "cannot read %s%s (%s)", c->path,
                 (env && *env) ? ", named by " CONFIG_ENV : "", strerror(errno));
        return 0;
    }
    int ok = cfg_parse(content, c, err);
    free(content);
    return ok;
}

/* ------------------------------------------------------------------------------------------------
 * Starting or adopting the interpreter (once per process; under runtime.lock)
 * --------------------------------------------------------------------------------------------- */

static const char FIX_HINT[] =
    "point the FMU at an installed CPython " Py_STRINGIFY(PY_MAJOR_VERSION) "."
    Py_STRINGIFY(PY_MINOR_VERSION) " with a shared libpython and numpy/scipy: "
    "`nfbc fmu-python FMU --python /path/to/python`, or set " CONFIG_ENV
    " to a file written by `nfbc fmu-python --write FILE --python /path/to/python`";

static int add_site_dirs(const PyCfg *cfg, Text *err)
{
    PyObject *site = py.PyImport_ImportModule("site");
    PyObject *add = site ? py.PyObject_GetAttrString(site, "addsitedir") : NULL;
    int ok = add != NULL;
    for (size_t i = 0; ok && i < cfg->n_site; i++) {
        PyObject *args = py.PyTuple_New(1);
        PyObject *dir = py.PyUnicode_DecodeFSDefault(cfg->site[i]);
        if (!args || !dir) {
            decref(args);
            decref(dir);
            ok = 0;
            break;
        }
        py.PyTuple_SetItem(args, 0, dir);
        PyObject *r = py.PyObject_CallObject(add, args);
        decref(args);
        ok = r != NULL;
        decref(r);
    }
    if (!ok) {
        char *why = exception_text(NULL);
        text_add(err, "site.addsitedir failed: %s", why ? why : "?");
        free(why);
    }
    decref(add);
    decref(site);
    return ok;
}

/* Initialise the interpreter of `api` (not running yet) as `cfg` says. The host keeps its SIGINT
 * disposition: CPython's signal module installs its own SIGINT handler when first imported
 * (whatever install_signal_handlers says), so it is imported here and the host's handler put
 * back; Ctrl-C still stops a C tool. */
static int start_interpreter(PyApi *api, const PyCfg *cfg, Text *err)
{
    struct sigaction host_sigint;
    int have_sigint = sigaction(SIGINT, NULL, &host_sigint) == 0;
    PyConfig config;
    api->PyConfig_InitIsolatedConfig(&config);
    config.site_import = 0;           /* the recorded site directories instead, below */
    config.install_signal_handlers = 0;
    config.user_site_directory = 0;
    PyStatus st = api->PyConfig_SetBytesString(&config, &config.home, cfg->home);
    if (!api->PyStatus_Exception(st) && cfg->executable && *cfg->executable)
        st = api->PyConfig_SetBytesString(&config, &config.executable, cfg->executable);
    if (!api->PyStatus_Exception(st))
        st = api->Py_InitializeFromConfig(&config);
    api->PyConfig_Clear(&config);
    if (api->PyStatus_Exception(st)) {
        text_add(err, "Python did not start with home %s: %s%s%s", cfg->home,
                 st.func ? st.func : "", st.func ? ": " : "", st.err_msg ? st.err_msg : "error");
        return 0;
    }
    py = *api;                        /* the GIL is held: add the site directories */
    PyObject *signal_module = py.PyImport_ImportModule("signal");
    decref(signal_module);
    py.PyErr_Clear();
    if (have_sigint)
        sigaction(SIGINT, &host_sigint, NULL);
    int ok = add_site_dirs(cfg, err);
    runtime.main_thread = api->PyEval_SaveThread();
    return ok;
}

/* A lock on the libpython file: two FMU binaries of one process (or two processes) never start
 * an interpreter at the same time. Returns the descriptor to close, or -1. */
static int lock_file(const char *path)
{
    int fd = open(path, O_RDONLY | O_CLOEXEC);
    if (fd >= 0) {
        while (flock(fd, LOCK_EX) != 0 && errno == EINTR) {
        }
    }
    return fd;
}

static int runtime_start(const char *resources, Text *err)
{
    /* 1. The process already has an interpreter (or at least a libpython in its global scope). */
    PyApi api;
    memset(&api, 0, sizeof api);
    int (*is_initialized)(void) = NULL;
    dlerror();
    void *sym = dlsym(RTLD_DEFAULT, "Py_IsInitialized");
    *(void **)&is_initialized = sym;
    if (is_initialized && is_initialized()) {
        if (!resolve_api(RTLD_DEFAULT, &api, 0, err))
            return 0;
        long major = 0, minor = 0;
        if (!parse_version(api.Py_GetVersion(), &major, &minor) || major != 3 || minor < 8) {
            text_add(err, "the process runs Python %s; the FMU needs CPython 3.8 or newer",
                     api.Py_GetVersion());
            return 0;
        }
        py = api;
        runtime.owned = 0;
        Text origin = {0};
        text_add(&origin, "the process's Python %.*s", (int)strcspn(api.Py_GetVersion(), " "),
                 api.Py_GetVersion());
        runtime.origin = origin.text;
        return 1;
    }

    /* 2. The recorded interpreter: load its libpython globally and start it. */
    PyCfg cfg;
    if (!cfg_load(resources, &cfg, err)) {
        cfg_free(&cfg);
        return 0;
    }
    int fd = lock_file(cfg.libpython);
    int ok = 0, started = 0;
    void *handle = NULL;
    if (is_initialized) {             /* a libpython is loaded but not started: start that one */
        handle = RTLD_DEFAULT;
    } else {
        handle = dlopen(cfg.libpython, RTLD_NOW | RTLD_GLOBAL);
        if (!handle) {
            const char *why = dlerror();
            text_add(err, "cannot load libpython %s (from %s): %s", cfg.libpython, cfg.path,
                     why ? why : "unknown error");
            goto done;
        }
    }
    if (!resolve_api(handle, &api, 1, err)) {
        text_add(err, " (%s, from %s)", handle == RTLD_DEFAULT ? "the libpython of the process"
                 : cfg.libpython, cfg.path);
        goto done;
    }
    long major = 0, minor = 0;
    const char *version = api.Py_GetVersion();
    if (!parse_version(version, &major, &minor) || major != PY_MAJOR_VERSION
            || minor != PY_MINOR_VERSION) {
        text_add(err, "%s is Python %.*s but this FMU's binary was compiled for Python %d.%d "
                 "(`nfbc fmu-python FMU --python` with that Python's executable recompiles it)",
                 cfg.libpython, (int)strcspn(version ? version : "?", " "), version ? version : "?",
                 PY_MAJOR_VERSION, PY_MINOR_VERSION);
        goto done;
    }
    started = 1;                      /* from here on the library stays loaded */
    if (api.Py_IsInitialized()) {     /* another FMU binary of this process started it meanwhile */
        py = api;
        runtime.owned = 0;
    } else {
        if (!start_interpreter(&api, &cfg, err)) {
            runtime.failure = copy_string(text_str(err));
            goto done;
        }
        runtime.owned = 1;
    }
    Text origin = {0};
    text_add(&origin, "Python %d.%d of %s (%s%s)", PY_MAJOR_VERSION, PY_MINOR_VERSION,
             cfg.libpython, cfg.path, getenv(CONFIG_ENV) && *getenv(CONFIG_ENV)
             ? ", named by " CONFIG_ENV : "");
    runtime.origin = origin.text;
    ok = 1;
done:
    /* a libpython refused before it ran (another version, a missing symbol) does not stay in the
     * process's global scope, where the next attempt would find it */
    if (!started && handle && handle != RTLD_DEFAULT)
        dlclose(handle);
    if (fd >= 0)
        close(fd);                    /* releases the lock */
    cfg_free(&cfg);
    return ok;
}

static int runtime_ready(const char *resources, Text *err)
{
    pthread_mutex_lock(&runtime.lock);
    int ok = runtime.ready;
    if (!ok && runtime.failure) {
        text_add(err, "%s", runtime.failure);
    } else if (!ok) {
        ok = runtime_start(resources, err);
        runtime.ready = ok;
    }
    pthread_mutex_unlock(&runtime.lock);
    return ok;
}

/* ------------------------------------------------------------------------------------------------
 * Instances and the calling sequence
 * --------------------------------------------------------------------------------------------- */

enum {
    S_INSTANTIATED = 1u << 0,
    S_INIT_MODE = 1u << 1,
    S_STEP_COMPLETE = 1u << 2,
    S_STEP_FAILED = 1u << 3,
    S_TERMINATED = 1u << 4,
    S_ERROR = 1u << 5,
};
#define S_ANY (S_INSTANTIATED | S_INIT_MODE | S_STEP_COMPLETE | S_STEP_FAILED | S_TERMINATED | S_ERROR)
#define S_VALUES_READABLE (S_INIT_MODE | S_STEP_COMPLETE | S_STEP_FAILED | S_TERMINATED | S_ERROR)
/* Settable: FMI 2.0 lists instantiated, initialization mode and step complete; step failed is
 * added because a discarded step leaves the slave as it was (see fmi2DoStep). */
#define S_VALUES_SETTABLE (S_INSTANTIATED | S_INIT_MODE | S_STEP_COMPLETE | S_STEP_FAILED)

static const struct { unsigned bit; const char *name; } STATE_NAMES[] = {
    {S_INSTANTIATED, "instantiated"}, {S_INIT_MODE, "initializationMode"},
    {S_STEP_COMPLETE, "stepComplete"}, {S_STEP_FAILED, "stepFailed"},
    {S_TERMINATED, "terminated"}, {S_ERROR, "error"},
};

typedef enum {
    F_SetDebugLogging, F_SetupExperiment, F_EnterInitializationMode, F_ExitInitializationMode,
    F_Terminate, F_Reset, F_GetReal, F_GetInteger, F_GetBoolean, F_GetString, F_SetReal,
    F_SetInteger, F_SetBoolean, F_SetString, F_GetFMUstate, F_SetFMUstate, F_FreeFMUstate,
    F_SerializedFMUstateSize, F_SerializeFMUstate, F_DeSerializeFMUstate, F_DoStep, F_GetStatus,
    F_GetRealStatus, F_GetIntegerStatus, F_GetBooleanStatus, F_GetStringStatus, F_COUNT
} Call;

/* One row per function: the states it may be called in (FMI 2.0 section 4.2.4, co-simulation). */
static const struct { const char *name; unsigned allowed; } CALLS[F_COUNT] = {
    [F_SetDebugLogging] = {"fmi2SetDebugLogging", S_ANY},
    [F_SetupExperiment] = {"fmi2SetupExperiment", S_INSTANTIATED},
    [F_EnterInitializationMode] = {"fmi2EnterInitializationMode", S_INSTANTIATED},
    [F_ExitInitializationMode] = {"fmi2ExitInitializationMode", S_INIT_MODE},
    [F_Terminate] = {"fmi2Terminate", S_STEP_COMPLETE | S_STEP_FAILED},
    [F_Reset] = {"fmi2Reset", S_ANY},
    [F_GetReal] = {"fmi2GetReal", S_VALUES_READABLE},
    [F_GetInteger] = {"fmi2GetInteger", S_VALUES_READABLE},
    [F_GetBoolean] = {"fmi2GetBoolean", S_VALUES_READABLE},
    [F_GetString] = {"fmi2GetString", S_VALUES_READABLE},
    [F_SetReal] = {"fmi2SetReal", S_VALUES_SETTABLE},
    [F_SetInteger] = {"fmi2SetInteger", S_VALUES_SETTABLE},
    [F_SetBoolean] = {"fmi2SetBoolean", S_VALUES_SETTABLE},
    [F_SetString] = {"fmi2SetString", S_VALUES_SETTABLE},
    [F_GetFMUstate] = {"fmi2GetFMUstate", S_ANY & ~S_ERROR},
    [F_SetFMUstate] = {"fmi2SetFMUstate", S_ANY},
    [F_FreeFMUstate] = {"fmi2FreeFMUstate", S_ANY},
    [F_SerializedFMUstateSize] = {"fmi2SerializedFMUstateSize", S_ANY},
    [F_SerializeFMUstate] = {"fmi2SerializeFMUstate", S_ANY},
    [F_DeSerializeFMUstate] = {"fmi2DeSerializeFMUstate", S_ANY},
    /* stepFailed: a discarded step leaves the slave at its last communication point */
    [F_DoStep] = {"fmi2DoStep", S_STEP_COMPLETE | S_STEP_FAILED},
    [F_GetStatus] = {"fmi2GetStatus", S_STEP_COMPLETE | S_STEP_FAILED | S_TERMINATED | S_ERROR},
    [F_GetRealStatus] = {"fmi2GetRealStatus", S_STEP_COMPLETE | S_STEP_FAILED | S_TERMINATED | S_ERROR},
    [F_GetIntegerStatus] = {"fmi2GetIntegerStatus", S_STEP_COMPLETE | S_STEP_FAILED | S_TERMINATED | S_ERROR},
    [F_GetBooleanStatus] = {"fmi2GetBooleanStatus", S_STEP_COMPLETE | S_STEP_FAILED | S_TERMINATED | S_ERROR},
    [F_GetStringStatus] = {"fmi2GetStringStatus", S_STEP_COMPLETE | S_STEP_FAILED | S_TERMINATED | S_ERROR},
};

/* The slave methods called in the stepping loop: their names as interned Python strings, made
 * once per instance (Instance.names), so that a call looks the method up without making its
 * name, a bound method or an argument tuple. */
typedef enum { M_DO_STEP, M_GET_REAL, M_GET_INTEGER, M_GET_BOOLEAN, M_GET_STRING, M_SET_REAL,
               M_SET_INTEGER, M_SET_BOOLEAN, M_SET_STRING, M_COUNT } Method;

static const char *const METHOD_NAMES[M_COUNT] = {
    [M_DO_STEP] = "do_step", [M_GET_REAL] = "get_real", [M_GET_INTEGER] = "get_integer",
    [M_GET_BOOLEAN] = "get_boolean", [M_GET_STRING] = "get_string", [M_SET_REAL] = "set_real",
    [M_SET_INTEGER] = "set_integer", [M_SET_BOOLEAN] = "set_boolean", [M_SET_STRING] = "set_string",
};

typedef struct {
    uint32_t magic;
    unsigned state;
    char *name;                       /* instanceName, copied */
    char *resources;                  /* resource directory (decoded path) */
    char *model;                      /* modelIdentifier: the slave class's name */
    fmi2CallbackLogger logger;
    fmi2ComponentEnvironment env;
    int logging_on;
    char **categories;                /* fmi2SetDebugLogging's list (NULL: all) */
    size_t n_categories;
    double last_time;                 /* fmi2LastSuccessfulTime */
    int wants_to_terminate;           /* fmi2Terminated */
    PyObject *cls, *kwargs, *slave, *queue;
    PyObject *strings;                /* keeps the strings of the last fmi2GetString alive */
    PyObject *names[M_COUNT];         /* METHOD_NAMES interned (NULL: not made) */
    char *last_error;                 /* last error message the slave logged in this call */
} Instance;

static const char *category_of(fmi2Status s)
{
    switch (s) {
    case fmi2Warning: return "logStatusWarning";
    case fmi2Discard: return "logStatusDiscard";
    case fmi2Error: return "logStatusError";
    case fmi2Fatal: return "logStatusFatal";
    default: return "logAll";
    }
}

/* Pass one message to an FMI logger: the text is its format, so '%' is doubled. */
static void emit(fmi2CallbackLogger logger, fmi2ComponentEnvironment env, const char *name,
                 fmi2Status status, const char *category, const char *text)
{
    if (!logger)
        return;
    size_t n = strnlen(text, MAX_MESSAGE), percent = 0;
    for (size_t i = 0; i < n; i++)
        percent += text[i] == '%';
    char *escaped = malloc(n + percent + 1);
    if (!escaped) {
        logger(env, name ? name : "", status, category, "(message lost: out of memory)");
        return;
    }
    size_t w = 0;
    for (size_t i = 0; i < n; i++) {
        escaped[w++] = text[i];
        if (text[i] == '%')
            escaped[w++] = '%';
    }
    escaped[w] = '\0';
    logger(env, name ? name : "", status, category, escaped);
    free(escaped);
}

static int wanted(const Instance *c, fmi2Status status, const char *category)
{
    if (status != fmi2OK)
        return 1;                     /* warnings and errors: always */
    if (!c->logging_on)
        return 0;
    if (!c->categories)
        return 1;
    for (size_t i = 0; i < c->n_categories; i++)
        if (!strcmp(c->categories[i], category) || !strcmp(c->categories[i], "logAll"))
            return 1;
    return 0;
}

static void log_text(const Instance *c, fmi2Status status, const char *category, const char *text)
{
    if (wanted(c, status, category))
        emit(c->logger, c->env, c->name, status, category, text);
}

static void log_fmt(const Instance *c, fmi2Status status, const char *fmt, ...)
    __attribute__((format(printf, 3, 4)));
static void log_fmt(const Instance *c, fmi2Status status, const char *fmt, ...)
{
    Text t = {0};
    va_list ap;
    va_start(ap, fmt);
    text_vadd(&t, fmt, ap);
    va_end(ap);
    log_text(c, status, category_of(status), text_str(&t));
    text_free(&t);
}

static void state_list(Text *t, unsigned mask)
{
    const char *sep = "";
    for (size_t i = 0; i < sizeof STATE_NAMES / sizeof STATE_NAMES[0]; i++) {
        if (mask & STATE_NAMES[i].bit) {
            text_add(t, "%s%s", sep, STATE_NAMES[i].name);
            sep = ", ";
        }
    }
}

/* The instance behind `c` if `call` is allowed in its state; NULL (logged if possible) if not. */
static Instance *checked(fmi2Component c, Call call)
{
    Instance *inst = c;
    if (!inst || inst->magic != INSTANCE_MAGIC)
        return NULL;
    if (!(inst->state & CALLS[call].allowed)) {
        Text t = {0};
        text_add(&t, "%s called in state ", CALLS[call].name);
        state_list(&t, inst->state);
        text_add(&t, "; allowed in: ");
        state_list(&t, CALLS[call].allowed);
        log_text(inst, fmi2Error, "logStatusError", text_str(&t));
        text_free(&t);
        return NULL;
    }
    return inst;
}

static fmi2Status bad_argument(const Instance *c, Call call, const char *what)
{
    log_fmt(c, fmi2Error, "%s: %s", CALLS[call].name, what);
    return fmi2Error;
}

/* ---- calls into the slave (the GIL held) ---------------------------------------------------- */

/* Forward the slave's queued messages (pythonfmu's LogMsg: msg, category, status) and empty
 * the queue. Keeps the last error-status text in c->last_error. */
static void drain_log(Instance *c)
{
    if (!c->queue)
        return;
    Py_ssize_t n = py.PyList_Size(c->queue);
    if (n <= 0) {                     /* nothing queued (the usual case), or not a list */
        if (n < 0)
            py.PyErr_Clear();
        return;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *item = py.PyList_GetItem(c->queue, i);  /* borrowed */
        PyObject *msg = item ? py.PyObject_GetAttrString(item, "msg") : NULL;
        PyObject *cat = item ? py.PyObject_GetAttrString(item, "category") : NULL;
        PyObject *st = item ? py.PyObject_GetAttrString(item, "status") : NULL;
        long status = st ? py.PyLong_AsLong(st) : 0;
        if (status < fmi2OK || status > fmi2Pending)
            status = fmi2Error;
        PyObject *msg_str = msg ? py.PyObject_Str(msg) : NULL;
        Py_ssize_t len = 0;
        const char *text = msg_str ? py.PyUnicode_AsUTF8AndSize(msg_str, &len) : NULL;
        const char *category = NULL;
        if (cat && cat != py.none)
            category = py.PyUnicode_AsUTF8AndSize(cat, &len);
        py.PyErr_Clear();
        if (!category)
            category = category_of((fmi2Status)status);
        if (text) {
            log_text(c, (fmi2Status)status, category, text);
            if (status >= fmi2Error) {
                free(c->last_error);
                c->last_error = copy_string(text);
            }
        }
        decref(msg_str);
        decref(msg);
        decref(cat);
        decref(st);
    }
    if (py.PyList_SetSlice(c->queue, 0, n, NULL) != 0)
        py.PyErr_Clear();
}

/* After a slave call returned NULL: log the exception (unless the slave logged the same text
 * just before raising it) and put the instance in the error state. */
static fmi2Status slave_failed(Instance *c, Call call)
{
    char *message = NULL;
    char *text = exception_text(&message);
    drain_log(c);
    if (!(message && c->last_error && !strcmp(message, c->last_error)))
        log_fmt(c, fmi2Error, "%s: the slave raised %s", CALLS[call].name, text ? text : "?");
    free(text);
    free(message);
    c->state = S_ERROR;
    return fmi2Error;
}

/* A new tuple of `n` objects (references stolen); NULL if any is NULL (the others released). */
static PyObject *tuple_of(int n, PyObject *a, PyObject *b, PyObject *d)
{
    PyObject *items[3] = {a, b, d};
    PyObject *t = NULL;
    int complete = 1;
    for (int i = 0; i < n; i++)
        complete &= items[i] != NULL;
    if (complete)
        t = py.PyTuple_New(n);
    for (int i = 0; i < n; i++) {
        if (t)
            py.PyTuple_SetItem(t, i, items[i]);
        else
            decref(items[i]);
    }
    return t;
}

/* obj.name(*args): a new reference or NULL (exception set). `args` (a tuple or NULL) is stolen;
 * a NULL `args` when `nargs` > 0 means building the arguments failed. */
static PyObject *call_method(PyObject *obj, const char *name, PyObject *args, int nargs)
{
    if (nargs > 0 && !args)
        return NULL;
    PyObject *fn = py.PyObject_GetAttrString(obj, name);
    PyObject *r = fn ? py.PyObject_CallObject(fn, args) : NULL;
    decref(fn);
    decref(args);
    return r;
}

/* What a slave method returned (`r`, a new reference, or NULL with the exception set): the
 * failure reported, or the log drained and `r` given to *result (or released). */
static fmi2Status slave_returned(Instance *c, Call call, PyObject *r, PyObject **result)
{
    if (!r)
        return slave_failed(c, call);
    drain_log(c);
    if (result)
        *result = r;
    else
        decref(r);
    return fmi2OK;
}

static fmi2Status slave_call(Instance *c, Call call, const char *method, PyObject *args,
                             int nargs, PyObject **result)
{
    free(c->last_error);
    c->last_error = NULL;
    return slave_returned(c, call, call_method(c->slave, method, args, nargs), result);
}

/* c->slave.<method>(a[, b]) as slave_call, the name from c->names (the references to `a` and
 * `b` are stolen; `a` NULL, or `b` NULL when `nargs` is 2, means building them failed). */
static fmi2Status slave_call_named(Instance *c, Call call, Method method, PyObject *a,
                                   PyObject *b, int nargs, PyObject **result)
{
    PyObject *name = c->names[method];
    if (!name)                        /* not made (out of memory at instantiation) */
        return slave_call(c, call, METHOD_NAMES[method], tuple_of(nargs, a, b, NULL), nargs,
                          result);
    free(c->last_error);
    c->last_error = NULL;
    PyObject *r = NULL;
    if (a && (nargs < 2 || b))
        r = nargs < 2 ? py.PyObject_CallMethodObjArgs(c->slave, name, a, NULL)
                      : py.PyObject_CallMethodObjArgs(c->slave, name, a, b, NULL);
    decref(a);
    decref(b);
    return slave_returned(c, call, r, result);
}

/* The slave object: the class called with the instantiation keywords. */
static PyObject *new_slave(Instance *c)
{
    PyObject *empty = py.PyTuple_New(0);
    PyObject *slave = empty ? py.PyObject_Call(c->cls, empty, c->kwargs) : NULL;
    decref(empty);
    return slave;
}

static void release_python(Instance *c)
{
    decref(c->strings);
    decref(c->queue);
    decref(c->slave);
    decref(c->kwargs);
    decref(c->cls);
    c->strings = c->queue = c->slave = c->kwargs = c->cls = NULL;
    for (int i = 0; i < M_COUNT; i++) {
        decref(c->names[i]);
        c->names[i] = NULL;
    }
}

static void free_instance(Instance *c)
{
    if (!c)
        return;
    c->magic = 0;
    for (size_t i = 0; i < c->n_categories; i++)
        free(c->categories[i]);
    free(c->categories);
    free(c->name);
    free(c->resources);
    free(c->model);
    free(c->last_error);
    free(c);
}

/* ------------------------------------------------------------------------------------------------
 * fmi2Instantiate and its helpers
 * --------------------------------------------------------------------------------------------- */

static int hex_value(char ch)
{
    if (ch >= '0' && ch <= '9') return ch - '0';
    if (ch >= 'a' && ch <= 'f') return ch - 'a' + 10;
    if (ch >= 'A' && ch <= 'F') return ch - 'A' + 10;
    return -1;
}

/* "file:///a%20b/resources/" -> "/a b/resources"; a plain absolute path is taken as it is. */
static char *resource_path(const char *uri, Text *err)
{
    const char *p = uri;
    if (!strncmp(p, "file://", 7)) {
        p += 7;
        if (!strncmp(p, "localhost/", 10))
            p += 9;
    } else if (!strncmp(p, "file:", 5)) {
        p += 5;
    }
    if (*p != '/') {
        text_add(err, "fmuResourceLocation '%s' is not a file URI of an absolute path", uri);
        return NULL;
    }
    size_t n = strlen(p);
    char *out = malloc(n + 1);
    if (!out) {
        text_add(err, "out of memory");
        return NULL;
    }
    size_t w = 0;
    for (size_t i = 0; i < n; i++) {
        if (p[i] == '%') {
            int h = i + 2 < n ? hex_value(p[i + 1]) : -1;
            int l = i + 2 < n ? hex_value(p[i + 2]) : -1;
            if (h < 0 || l < 0 || (h == 0 && l == 0)) {
                text_add(err, "fmuResourceLocation '%s': invalid escape at position %zu", uri,
                         (size_t)(p - uri) + i);
                free(out);
                return NULL;
            }
            out[w++] = (char)(h * 16 + l);
            i += 2;
        } else {
            out[w++] = p[i];
        }
    }
    out[w] = '\0';
    while (w > 1 && out[w - 1] == '/')
        out[--w] = '\0';
    return out;
}

/* This library's file name without ".so": the FMU's modelIdentifier. */
static char *model_identifier(Text *err)
{
    Dl_info info;
    if (!dladdr((void *)&fmi2Instantiate, &info) || !info.dli_fname) {
        text_add(err, "cannot tell the FMU binary's own file name (dladdr)");
        return NULL;
    }
    const char *base = strrchr(info.dli_fname, '/');
    base = base ? base + 1 : info.dli_fname;
    size_t n = strlen(base);
    if (n > 3 && !strcmp(base + n - 3, ".so"))
        n -= 3;
    if (n == 0) {
        text_add(err, "the FMU binary's file name %s gives no model identifier", info.dli_fname);
        return NULL;
    }
    return copy_bytes(base, n);
}

/* The fmuGUID must be the modelDescription's guid when the model description is next to the
 * resources (as the FMI standard lays an unpacked FMU out). */
static int guid_matches(const char *resources, const char *guid, Text *err)
{
    const char *slash = strrchr(resources, '/');
    if (!slash)
        return 1;
    Text path = {0};
    text_add(&path, "%.*s/modelDescription.xml", (int)(slash - resources), resources);
    int fd = path.text ? open(path.text, O_RDONLY | O_CLOEXEC) : -1;
    text_free(&path);
    if (fd < 0)
        return 1;                     /* not laid out as an unpacked FMU: nothing to compare */
    char *head = malloc(MAX_MD_HEAD + 1);
    size_t len = 0;
    while (head && len < MAX_MD_HEAD) {
        ssize_t r = read(fd, head + len, MAX_MD_HEAD - len);
        if (r < 0 && errno == EINTR)
            continue;
        if (r <= 0)
            break;
        len += (size_t)r;
    }
    close(fd);
    if (!head)
        return 1;
    head[len] = '\0';
    int ok = 1;
    const char *root = strstr(head, "<fmiModelDescription");
    const char *end = root ? strchr(root, '>') : NULL;
    const char *attr = root ? strstr(root, " guid=\"") : NULL;
    if (attr && end && attr < end) {
        attr += 7;
        const char *close_quote = strchr(attr, '"');
        if (close_quote && close_quote < end) {
            size_t n = (size_t)(close_quote - attr);
            if (strlen(guid) != n || strncmp(guid, attr, n) != 0) {
                text_add(err, "fmuGUID '%s' is not this FMU's guid '%.*s' (modelDescription.xml)",
                         guid, (int)n, attr);
                ok = 0;
            }
        }
    }
    free(head);
    return ok;
}

/* The first line of resources/<name>, trimmed (malloc'ed), or NULL. */
static char *first_line(const char *resources, const char *name, Text *err)
{
    char *path = join_path(resources, name);
    char *content = path ? read_text_file(path, MAX_TEXT_FILE, NULL) : NULL;
    if (!content) {
        text_add(err, "cannot read %s (%s)", path ? path : name, strerror(errno));
        free(path);
        return NULL;
    }
    free(path);
    content[strcspn(content, "\n")] = '\0';
    char *line = copy_string(trim(content));
    free(content);
    return line;
}

/* Import names of resources/requirements.txt ("numpy>=1.26" -> "numpy") that the interpreter
 * cannot find, as "numpy, scipy" in *missing. Returns 0 if the check itself failed. */
static int check_requirements(const char *resources, Text *missing, Text *err)
{
    char *path = join_path(resources, "requirements.txt");
    char *content = path ? read_text_file(path, MAX_TEXT_FILE, NULL) : NULL;
    free(path);
    if (!content)
        return 1;                     /* nothing required */
    PyObject *util = py.PyImport_ImportModule("importlib.util");
    PyObject *find_spec = util ? py.PyObject_GetAttrString(util, "find_spec") : NULL;
    int ok = find_spec != NULL;
    for (char *line = content; ok && line; ) {
        char *next = strchr(line, '\n');
        if (next)
            *next++ = '\0';
        char *s = trim(line);
        line = next;
        size_t n = strspn(s, "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.-");
        if (n == 0 || *s == '#')
            continue;
        s[n] = '\0';
        for (char *q = s; *q; q++)
            *q = (*q == '-') ? '_' : (char)((*q >= 'A' && *q <= 'Z') ? *q - 'A' + 'a' : *q);
        PyObject *spec = call_method(util, "find_spec", tuple_of(1, py.PyUnicode_FromString(s),
                                                                 NULL, NULL), 1);
        if (!spec || spec == py.none)
            text_add(missing, "%s%s", missing->len ? ", " : "", s);
        py.PyErr_Clear();
        decref(spec);
    }
    if (!ok) {
        char *why = exception_text(NULL);
        text_add(err, "importlib.util.find_spec is not available: %s", why ? why : "?");
        free(why);
    }
    decref(find_spec);
    decref(util);
    free(content);
    return ok;
}

static PyObject *sys_attr(const char *name)
{
    PyObject *sys = py.PyImport_ImportModule("sys");
    PyObject *v = sys ? py.PyObject_GetAttrString(sys, name) : NULL;
    decref(sys);
    return v;
}

/* Import the entry module (resources/slavemodule.txt) with the resource directory at the front
 * of sys.path, and return its class named like the model. */
static PyObject *slave_class(Instance *c, Text *err)
{
    char *module = first_line(c->resources, "slavemodule.txt", err);
    if (!module)
        return NULL;
    PyObject *path = sys_attr("path");
    PyObject *dir = py.PyUnicode_DecodeFSDefault(c->resources);
    PyObject *mod = NULL, *cls = NULL;
    if (path && dir && py.PyList_Insert(path, 0, dir) == 0) {
        mod = py.PyImport_ImportModule(module);
        if (!mod) {
            char *why = exception_text(NULL);
            text_add(err, "importing %s from %s failed: %s", module, c->resources, why ? why : "?");
            free(why);
        }
        /* the entry module takes the directory out itself; if it is still there, remove it */
        py.Py_IncRef(dir);
        PyObject *r = call_method(path, "remove", tuple_of(1, dir, NULL, NULL), 1);
        decref(r);
        py.PyErr_Clear();
    } else {
        char *why = exception_text(NULL);
        text_add(err, "cannot put %s on sys.path: %s", c->resources, why ? why : "?");
        free(why);
    }
    if (mod) {
        cls = py.PyObject_GetAttrString(mod, c->model);
        if (!cls) {
            py.PyErr_Clear();
            text_add(err, "module %s has no class %s", module, c->model);
        }
    }
    decref(mod);
    decref(dir);
    decref(path);
    free(module);
    return cls;
}

static PyObject *slave_kwargs(const Instance *c, int visible)
{
    PyObject *kw = py.PyDict_New();
    if (!kw)
        return NULL;
    PyObject *values[4] = {py.PyUnicode_FromString(c->name),
                           py.PyUnicode_DecodeFSDefault(c->resources),
                           py.PyLong_FromLong(visible ? 1 : 0),
                           py.PyUnicode_FromString("nfbc")};
    static const char *const keys[4] = {"instance_name", "resources", "visible", "fmi_binary"};
    int ok = 1;
    for (int i = 0; i < 4; i++) {
        ok = ok && values[i] && py.PyDict_SetItemString(kw, keys[i], values[i]) == 0;
        decref(values[i]);
    }
    if (!ok) {
        decref(kw);
        return NULL;
    }
    return kw;
}

/* Create the Python side of `c`; on failure one line in *err. */
static int create_slave(Instance *c, int visible, Text *err)
{
    Text missing = {0};
    if (!check_requirements(c->resources, &missing, err))
        return 0;
    if (missing.len) {
        PyObject *exe = sys_attr("executable");
        Py_ssize_t n = 0;
        const char *exe_s = exe ? py.PyUnicode_AsUTF8AndSize(exe, &n) : NULL;
        py.PyErr_Clear();
        Text names = {0};             /* "numpy, scipy" -> "numpy scipy" */
        for (const char *q = text_str(&missing); *q; q++)
            if (*q != ',')
                text_add(&names, "%c", *q);
        text_add(err, "%s cannot import %s (resources/requirements.txt). Install %s there "
                 "(`%s -m pip install %s`), or %s", runtime.origin, text_str(&missing),
                 strchr(text_str(&missing), ',') ? "them" : "it",
                 exe_s && *exe_s ? exe_s : "python", text_str(&names), FIX_HINT);
        text_free(&names);
        decref(exe);
        text_free(&missing);
        return 0;
    }
    text_free(&missing);
    c->cls = slave_class(c, err);
    if (!c->cls)
        return 0;
    c->kwargs = slave_kwargs(c, visible);
    c->slave = c->kwargs ? new_slave(c) : NULL;
    c->queue = c->slave ? call_method(c->slave, "_get_log_queue", NULL, 0) : NULL;
    if (!c->queue || py.PyList_Size(c->queue) < 0) {
        char *why = exception_text(NULL);
        text_add(err, "creating the %s slave failed: %s", c->model, why ? why : "?");
        free(why);
        drain_log(c);
        return 0;
    }
    drain_log(c);
    for (int i = 0; i < M_COUNT; i++) {   /* a name not made: that call makes it each time */
        c->names[i] = py.PyUnicode_InternFromString(METHOD_NAMES[i]);
        if (!c->names[i])
            py.PyErr_Clear();
    }
    return 1;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn)
{
    if (!functions)
        return NULL;                  /* nowhere to say why */
    fmi2CallbackLogger logger = functions->logger;
    fmi2ComponentEnvironment env = functions->componentEnvironment;
    const char *name = instanceName && *instanceName ? instanceName : "?";
    Text err = {0};
    Instance *c = NULL;
    if (!instanceName || !*instanceName)
        text_add(&err, "fmi2Instantiate: instanceName must be a non-empty string");
    else if (fmuType != fmi2CoSimulation)
        text_add(&err, "fmi2Instantiate: this FMU supports co-simulation only (fmuType %d)",
                 (int)fmuType);
    else if (!fmuGUID)
        text_add(&err, "fmi2Instantiate: fmuGUID is NULL");
    else if (!fmuResourceLocation)
        text_add(&err, "fmi2Instantiate: fmuResourceLocation is NULL");
    if (err.len)
        goto fail;
    c = calloc(1, sizeof *c);
    if (!c || !(c->name = copy_string(instanceName))) {
        text_add(&err, "fmi2Instantiate: out of memory");
        goto fail;
    }
    c->logger = logger;
    c->env = env;
    c->logging_on = loggingOn != fmi2False;
    if (!(c->resources = resource_path(fmuResourceLocation, &err))
            || !(c->model = model_identifier(&err)) || !guid_matches(c->resources, fmuGUID, &err))
        goto fail;
    if (!runtime_ready(c->resources, &err)) {
        Text line = {0};
        text_add(&line, "%s: no usable Python: %s. Fix: %s", c->model, text_str(&err), FIX_HINT);
        text_free(&err);
        err = line;
        goto fail;
    }
    PyGILState_STATE gil = py.PyGILState_Ensure();
    int ok = create_slave(c, visible != fmi2False, &err);
    if (!ok) {
        release_python(c);
        Text line = {0};
        text_add(&line, "%s: %s", c->model, text_str(&err));
        text_free(&err);
        err = line;
    }
    py.PyGILState_Release(gil);
    if (!ok)
        goto fail;
    c->magic = INSTANCE_MAGIC;
    c->state = S_INSTANTIATED;
    return c;
fail:
    if (err.text)
        one_line(err.text);
    emit(logger, env, name, fmi2Error, "logStatusError", text_str(&err));
    text_free(&err);
    free_instance(c);
    return NULL;
}

void fmi2FreeInstance(fmi2Component component)
{
    Instance *c = component;
    if (!c || c->magic != INSTANCE_MAGIC)
        return;
    PyGILState_STATE gil = py.PyGILState_Ensure();
    release_python(c);
    py.PyGILState_Release(gil);
    free_instance(c);
}

/* ------------------------------------------------------------------------------------------------
 * Common and co-simulation functions
 * --------------------------------------------------------------------------------------------- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component component, fmi2Boolean loggingOn,
                               size_t nCategories, const fmi2String categories[])
{
    Instance *c = checked(component, F_SetDebugLogging);
    if (!c)
        return fmi2Error;
    if (nCategories > 0 && !categories)
        return bad_argument(c, F_SetDebugLogging, "categories is NULL with nCategories > 0");
    if (nCategories > MAX_CATEGORIES)
        return bad_argument(c, F_SetDebugLogging, "more than 256 categories");
    for (size_t i = 0; i < nCategories; i++)
        if (!categories[i])
            return bad_argument(c, F_SetDebugLogging, "a category is NULL");
    /* every category must be one the model declares (the slave class's log_categories) */
    PyGILState_STATE gil = py.PyGILState_Ensure();
    PyObject *known = py.PyObject_GetAttrString(c->cls, "log_categories");
    size_t unknown = nCategories;
    for (size_t i = 0; known && i < nCategories; i++) {
        PyObject *s = py.PyUnicode_FromString(categories[i]);
        int has = s ? py.PySequence_Contains(known, s) : -1;
        decref(s);
        if (has != 1) {
            unknown = i;
            break;
        }
    }
    py.PyErr_Clear();
    decref(known);
    py.PyGILState_Release(gil);
    if (unknown < nCategories) {
        log_fmt(c, fmi2Error, "fmi2SetDebugLogging: unknown log category '%s' (see the "
                "modelDescription's LogCategories)", categories[unknown]);
        return fmi2Error;
    }
    char **copy = NULL;
    if (nCategories > 0) {
        copy = calloc(nCategories, sizeof *copy);
        for (size_t i = 0; copy && i < nCategories; i++) {
            copy[i] = copy_string(categories[i]);
            if (!copy[i]) {
                for (size_t j = 0; j < i; j++)
                    free(copy[j]);
                free(copy);
                copy = NULL;
            }
        }
        if (!copy)
            return bad_argument(c, F_SetDebugLogging, "out of memory");
    }
    for (size_t i = 0; i < c->n_categories; i++)
        free(c->categories[i]);
    free(c->categories);
    c->categories = copy;
    c->n_categories = nCategories;
    c->logging_on = loggingOn != fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component component, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime, fmi2Boolean stopTimeDefined,
                               fmi2Real stopTime)
{
    Instance *c = checked(component, F_SetupExperiment);
    if (!c)
        return fmi2Error;
    PyGILState_STATE gil = py.PyGILState_Ensure();
    PyObject *stop = stopTimeDefined ? py.PyFloat_FromDouble(stopTime) : (py.Py_IncRef(py.none), py.none);
    PyObject *tol = toleranceDefined ? py.PyFloat_FromDouble(tolerance) : (py.Py_IncRef(py.none), py.none);
    fmi2Status s = slave_call(c, F_SetupExperiment, "setup_experiment",
                              tuple_of(3, py.PyFloat_FromDouble(startTime), stop, tol), 3, NULL);
    py.PyGILState_Release(gil);
    if (s == fmi2OK)
        c->last_time = startTime;
    return s;
}

static fmi2Status simple_call(fmi2Component component, Call call, const char *method,
                              unsigned next_state)
{
    Instance *c = checked(component, call);
    if (!c)
        return fmi2Error;
    PyGILState_STATE gil = py.PyGILState_Ensure();
    fmi2Status s = slave_call(c, call, method, NULL, 0, NULL);
    py.PyGILState_Release(gil);
    if (s == fmi2OK)
        c->state = next_state;
    return s;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    return simple_call(c, F_EnterInitializationMode, "enter_initialization_mode", S_INIT_MODE);
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    return simple_call(c, F_ExitInitializationMode, "exit_initialization_mode", S_STEP_COMPLETE);
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    return simple_call(c, F_Terminate, "terminate", S_TERMINATED);
}

fmi2Status fmi2Reset(fmi2Component component)
{
    Instance *c = checked(component, F_Reset);
    if (!c)
        return fmi2Error;
    PyGILState_STATE gil = py.PyGILState_Ensure();
    free(c->last_error);
    c->last_error = NULL;
    PyObject *slave = new_slave(c);
    PyObject *queue = slave ? call_method(slave, "_get_log_queue", NULL, 0) : NULL;
    fmi2Status s = fmi2OK;
    if (!queue || py.PyList_Size(queue) < 0) {
        decref(queue);
        decref(slave);
        s = slave_failed(c, F_Reset);
    } else {
        drain_log(c);                 /* the old slave's last messages */
        decref(c->queue);
        decref(c->slave);
        decref(c->strings);
        c->strings = NULL;
        c->slave = slave;
        c->queue = queue;
        drain_log(c);
        c->state = S_INSTANTIATED;
        c->last_time = 0.0;
        c->wants_to_terminate = 0;
    }
    py.PyGILState_Release(gil);
    return s;
}

fmi2Status fmi2DoStep(fmi2Component component, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    (void)noSetFMUStatePriorToCurrentPoint;
    Instance *c = checked(component, F_DoStep);
    if (!c)
        return fmi2Error;
    PyGILState_STATE gil = py.PyGILState_Ensure();
    PyObject *result = NULL;
    fmi2Status s = slave_call_named(c, F_DoStep, M_DO_STEP,
                                    py.PyFloat_FromDouble(currentCommunicationPoint),
                                    py.PyFloat_FromDouble(communicationStepSize), 2, &result);
    if (s == fmi2OK) {
        int done = py.PyObject_IsTrue(result);
        decref(result);
        if (done < 0) {
            s = slave_failed(c, F_DoStep);
        } else if (done) {
            c->state = S_STEP_COMPLETE;
            c->last_time = currentCommunicationPoint + communicationStepSize;
            c->wants_to_terminate = 0;
        } else {                      /* refused, the slave's state unchanged (it logged why) */
            c->state = S_STEP_FAILED;
            c->wants_to_terminate = 1;
            s = fmi2Discard;
        }
    }
    py.PyGILState_Release(gil);
    return s;
}

fmi2Status fmi2CancelStep(fmi2Component component)
{
    Instance *c = component;
    if (!c || c->magic != INSTANCE_MAGIC)
        return fmi2Error;
    log_fmt(c, fmi2Error, "fmi2CancelStep: fmi2DoStep never runs asynchronously here");
    return fmi2Error;
}

/* ---- values ------------------------------------------------------------------------------- */

typedef enum { V_REAL, V_INTEGER, V_BOOLEAN, V_STRING } Kind;

static const struct { Call get, set; Method getter, setter; } KINDS[] = {
    [V_REAL] = {F_GetReal, F_SetReal, M_GET_REAL, M_SET_REAL},
    [V_INTEGER] = {F_GetInteger, F_SetInteger, M_GET_INTEGER, M_SET_INTEGER},
    [V_BOOLEAN] = {F_GetBoolean, F_SetBoolean, M_GET_BOOLEAN, M_SET_BOOLEAN},
    [V_STRING] = {F_GetString, F_SetString, M_GET_STRING, M_SET_STRING},
};

static PyObject *vr_list(const fmi2ValueReference vr[], size_t nvr)
{
    PyObject *list = py.PyList_New((Py_ssize_t)nvr);
    for (size_t i = 0; list && i < nvr; i++) {
        PyObject *v = py.PyLong_FromUnsignedLong(vr[i]);
        if (!v || py.PyList_SetItem(list, (Py_ssize_t)i, v) != 0) {
            decref(list);
            list = NULL;
        }
    }
    return list;
}

static fmi2Status check_vr_args(Instance *c, Call call, const fmi2ValueReference vr[], size_t nvr,
                                const void *value)
{
    if (!vr)
        return bad_argument(c, call, "vr is NULL with nvr > 0");
    if (!value)
        return bad_argument(c, call, "value is NULL with nvr > 0");
    if (nvr > MAX_VALUES)
        return bad_argument(c, call, "nvr is larger than 2^24");
    return fmi2OK;
}

static fmi2Status get_values(fmi2Component component, Kind kind, const fmi2ValueReference vr[],
                             size_t nvr, void *value)
{
    Call call = KINDS[kind].get;
    Instance *c = checked(component, call);
    if (!c)
        return fmi2Error;
    if (nvr == 0)
        return fmi2OK;
    if (check_vr_args(c, call, vr, nvr, value) != fmi2OK)
        return fmi2Error;
    PyGILState_STATE gil = py.PyGILState_Ensure();
    PyObject *result = NULL;
    fmi2Status s = slave_call_named(c, call, KINDS[kind].getter, vr_list(vr, nvr), NULL, 1,
                                    &result);
    PyObject *strings = NULL;
    if (s == fmi2OK) {
        Py_ssize_t n = py.PySequence_Size(result);
        if (n != (Py_ssize_t)nvr) {
            py.PyErr_Clear();
            log_fmt(c, fmi2Error, "%s: the slave returned %zd values for %zu value references",
                    CALLS[call].name, n, nvr);
            c->state = S_ERROR;
            s = fmi2Error;
        }
        if (s == fmi2OK && kind == V_STRING && !(strings = py.PyList_New((Py_ssize_t)nvr)))
            s = slave_failed(c, call);
        for (size_t i = 0; s == fmi2OK && i < nvr; i++) {
            PyObject *item = py.PySequence_GetItem(result, (Py_ssize_t)i);
            int bad = item == NULL;
            if (!bad && kind == V_REAL) {
                double d = py.PyFloat_AsDouble(item);
                bad = d == -1.0 && py.PyErr_Occurred();
                if (!bad)
                    ((fmi2Real *)value)[i] = d;
            } else if (!bad && kind == V_INTEGER) {
                long v = py.PyLong_AsLong(item);
                bad = v == -1 && py.PyErr_Occurred();
                if (!bad && (v < INT_MIN || v > INT_MAX)) {
                    log_fmt(c, fmi2Error, "%s: value %ld of value reference %u is outside the "
                            "fmi2Integer range", CALLS[call].name, v, vr[i]);
                    decref(item);
                    c->state = S_ERROR;
                    s = fmi2Error;
                    break;
                }
                if (!bad)
                    ((fmi2Integer *)value)[i] = (fmi2Integer)v;
            } else if (!bad && kind == V_BOOLEAN) {
                int v = py.PyObject_IsTrue(item);
                bad = v < 0;
                if (!bad)
                    ((fmi2Boolean *)value)[i] = v ? fmi2True : fmi2False;
            } else if (!bad) {        /* V_STRING: the text lives as long as `strings` */
                Py_ssize_t len = 0;
                const char *text = py.PyUnicode_AsUTF8AndSize(item, &len);
                bad = text == NULL;
                if (!bad) {
                    ((fmi2String *)value)[i] = text;
                    py.Py_IncRef(item);
                    py.PyList_SetItem(strings, (Py_ssize_t)i, item);
                }
            }
            decref(item);
            if (bad)
                s = slave_failed(c, call);
        }
        decref(result);
    }
    if (kind == V_STRING) {
        if (s == fmi2OK) {
            decref(c->strings);
            c->strings = strings;
        } else {
            decref(strings);
        }
    }
    py.PyGILState_Release(gil);
    return s;
}

static fmi2Status set_values(fmi2Component component, Kind kind, const fmi2ValueReference vr[],
                             size_t nvr, const void *value)
{
    Call call = KINDS[kind].set;
    Instance *c = checked(component, call);
    if (!c)
        return fmi2Error;
    if (nvr == 0)
        return fmi2OK;
    if (check_vr_args(c, call, vr, nvr, value) != fmi2OK)
        return fmi2Error;
    if (kind == V_STRING)
        for (size_t i = 0; i < nvr; i++)
            if (!((const fmi2String *)value)[i])
                return bad_argument(c, call, "a value is NULL");
    PyGILState_STATE gil = py.PyGILState_Ensure();
    PyObject *values = py.PyList_New((Py_ssize_t)nvr);
    for (size_t i = 0; values && i < nvr; i++) {
        PyObject *v = NULL;
        switch (kind) {
        case V_REAL: v = py.PyFloat_FromDouble(((const fmi2Real *)value)[i]); break;
        case V_INTEGER: v = py.PyLong_FromLong(((const fmi2Integer *)value)[i]); break;
        case V_BOOLEAN: v = py.PyBool_FromLong(((const fmi2Boolean *)value)[i] != fmi2False); break;
        case V_STRING: v = py.PyUnicode_FromString(((const fmi2String *)value)[i]); break;
        }
        if (!v || py.PyList_SetItem(values, (Py_ssize_t)i, v) != 0) {
            decref(values);
            values = NULL;
        }
    }
    fmi2Status s = slave_call_named(c, call, KINDS[kind].setter, vr_list(vr, nvr), values, 2,
                                    NULL);
    py.PyGILState_Release(gil);
    return s;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    return get_values(c, V_REAL, vr, nvr, value);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[])
{
    return get_values(c, V_INTEGER, vr, nvr, value);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[])
{
    return get_values(c, V_BOOLEAN, vr, nvr, value);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[])
{
    return get_values(c, V_STRING, vr, nvr, value);
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[])
{
    return set_values(c, V_REAL, vr, nvr, value);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[])
{
    return set_values(c, V_INTEGER, vr, nvr, value);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[])
{
    return set_values(c, V_BOOLEAN, vr, nvr, value);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[])
{
    return set_values(c, V_STRING, vr, nvr, value);
}

/* ---- FMU state ------------------------------------------------------------------------------- */

/* A state: the slave's (a Python object from _get_fmu_state) and this binary's calling-sequence
 * state. Serialised as a 24-byte header (magic, state, fmi2Terminated, last successful time) and
 * the slave's bytes (_fmu_state_to_bytes). */
typedef struct {
    uint32_t magic;
    unsigned state;
    int wants_to_terminate;
    double last_time;
    PyObject *obj;
    PyObject *bytes;                  /* the serialised slave state, made once */
} StateBox;

static const char SERIAL_MAGIC[8] = {'N', 'F', 'B', 'C', 'S', 'T', '0', '1'};
#define SERIAL_HEADER 24

static StateBox *checked_box(Instance *c, Call call, fmi2FMUstate state)
{
    StateBox *box = state;
    if (!box) {
        bad_argument(c, call, "FMUstate is NULL");
        return NULL;
    }
    if (box->magic != STATE_MAGIC) {
        bad_argument(c, call, "FMUstate was not made by fmi2GetFMUstate or fmi2DeSerializeFMUstate "
                     "of this FMU, or was freed");
        return NULL;
    }
    return box;
}

fmi2Status fmi2GetFMUstate(fmi2Component component, fmi2FMUstate *FMUstate)
{
    Instance *c = checked(component, F_GetFMUstate);
    if (!c)
        return fmi2Error;
    if (!FMUstate)
        return bad_argument(c, F_GetFMUstate, "FMUstate is NULL");
    StateBox *box = *FMUstate ? checked_box(c, F_GetFMUstate, *FMUstate) : calloc(1, sizeof *box);
    if (!box)
        return *FMUstate ? fmi2Error : bad_argument(c, F_GetFMUstate, "out of memory");
    PyGILState_STATE gil = py.PyGILState_Ensure();
    PyObject *obj = NULL;
    fmi2Status s = slave_call(c, F_GetFMUstate, "_get_fmu_state", NULL, 0, &obj);
    if (s == fmi2OK) {
        decref(box->obj);
        decref(box->bytes);
        box->obj = obj;
        box->bytes = NULL;
        box->magic = STATE_MAGIC;
        box->state = c->state;
        box->wants_to_terminate = c->wants_to_terminate;
        box->last_time = c->last_time;
        *FMUstate = box;
    } else if (!*FMUstate) {
        free(box);
    }
    py.PyGILState_Release(gil);
    return s;
}

fmi2Status fmi2SetFMUstate(fmi2Component component, fmi2FMUstate FMUstate)
{
    Instance *c = checked(component, F_SetFMUstate);
    if (!c)
        return fmi2Error;
    StateBox *box = checked_box(c, F_SetFMUstate, FMUstate);
    if (!box)
        return fmi2Error;
    PyGILState_STATE gil = py.PyGILState_Ensure();
    py.Py_IncRef(box->obj);
    fmi2Status s = slave_call(c, F_SetFMUstate, "_set_fmu_state", tuple_of(1, box->obj, NULL, NULL),
                              1, NULL);
    py.PyGILState_Release(gil);
    if (s == fmi2OK) {
        c->state = box->state;
        c->wants_to_terminate = box->wants_to_terminate;
        c->last_time = box->last_time;
    }
    return s;
}

fmi2Status fmi2FreeFMUstate(fmi2Component component, fmi2FMUstate *FMUstate)
{
    Instance *c = checked(component, F_FreeFMUstate);
    if (!c)
        return fmi2Error;
    if (!FMUstate)
        return bad_argument(c, F_FreeFMUstate, "FMUstate is NULL");
    if (!*FMUstate)
        return fmi2OK;
    StateBox *box = checked_box(c, F_FreeFMUstate, *FMUstate);
    if (!box)
        return fmi2Error;
    PyGILState_STATE gil = py.PyGILState_Ensure();
    decref(box->obj);
    decref(box->bytes);
    py.PyGILState_Release(gil);
    box->magic = 0;
    free(box);
    *FMUstate = NULL;
    return fmi2OK;
}

/* The slave's bytes of `box` (made once; the GIL held). */
static fmi2Status state_bytes(Instance *c, Call call, StateBox *box, char **data, Py_ssize_t *len)
{
    if (!box->bytes) {
        py.Py_IncRef(box->obj);
        free(c->last_error);
        c->last_error = NULL;
        box->bytes = call_method(c->cls, "_fmu_state_to_bytes", tuple_of(1, box->obj, NULL, NULL), 1);
        if (!box->bytes)
            return slave_failed(c, call);
        drain_log(c);
    }
    if (py.PyBytes_AsStringAndSize(box->bytes, data, len) != 0) {
        decref(box->bytes);
        box->bytes = NULL;
        return slave_failed(c, call);
    }
    if ((size_t)*len > SIZE_MAX - SERIAL_HEADER) {
        log_fmt(c, fmi2Error, "%s: the state is too large", CALLS[call].name);
        return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component component, fmi2FMUstate FMUstate, size_t *size)
{
    Instance *c = checked(component, F_SerializedFMUstateSize);
    if (!c)
        return fmi2Error;
    if (!size)
        return bad_argument(c, F_SerializedFMUstateSize, "size is NULL");
    StateBox *box = checked_box(c, F_SerializedFMUstateSize, FMUstate);
    if (!box)
        return fmi2Error;
    PyGILState_STATE gil = py.PyGILState_Ensure();
    char *data = NULL;
    Py_ssize_t len = 0;
    fmi2Status s = state_bytes(c, F_SerializedFMUstateSize, box, &data, &len);
    py.PyGILState_Release(gil);
    if (s == fmi2OK)
        *size = SERIAL_HEADER + (size_t)len;
    return s;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component component, fmi2FMUstate FMUstate,
                                 fmi2Byte serializedState[], size_t size)
{
    Instance *c = checked(component, F_SerializeFMUstate);
    if (!c)
        return fmi2Error;
    if (!serializedState)
        return bad_argument(c, F_SerializeFMUstate, "serializedState is NULL");
    StateBox *box = checked_box(c, F_SerializeFMUstate, FMUstate);
    if (!box)
        return fmi2Error;
    PyGILState_STATE gil = py.PyGILState_Ensure();
    char *data = NULL;
    Py_ssize_t len = 0;
    fmi2Status s = state_bytes(c, F_SerializeFMUstate, box, &data, &len);
    if (s == fmi2OK && size < SERIAL_HEADER + (size_t)len) {
        log_fmt(c, fmi2Error, "fmi2SerializeFMUstate: size %zu is smaller than the %zu bytes that "
                "fmi2SerializedFMUstateSize gives", size, SERIAL_HEADER + (size_t)len);
        s = fmi2Error;
    }
    if (s == fmi2OK) {
        uint32_t st = box->state, term = (uint32_t)box->wants_to_terminate;
        memcpy(serializedState, SERIAL_MAGIC, 8);
        memcpy(serializedState + 8, &st, 4);
        memcpy(serializedState + 12, &term, 4);
        memcpy(serializedState + 16, &box->last_time, 8);
        memcpy(serializedState + SERIAL_HEADER, data, (size_t)len);
    }
    py.PyGILState_Release(gil);
    return s;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component component, const fmi2Byte serializedState[],
                                   size_t size, fmi2FMUstate *FMUstate)
{
    Instance *c = checked(component, F_DeSerializeFMUstate);
    if (!c)
        return fmi2Error;
    if (!serializedState || !FMUstate)
        return bad_argument(c, F_DeSerializeFMUstate, "serializedState or FMUstate is NULL");
    uint32_t st = 0, term = 0;
    double last = 0.0;
    if (size >= SERIAL_HEADER) {
        memcpy(&st, serializedState + 8, 4);
        memcpy(&term, serializedState + 12, 4);
        memcpy(&last, serializedState + 16, 8);
    }
    int valid_state = 0;
    for (size_t i = 0; i < sizeof STATE_NAMES / sizeof STATE_NAMES[0]; i++)
        valid_state |= st == STATE_NAMES[i].bit;
    if (size < SERIAL_HEADER || memcmp(serializedState, SERIAL_MAGIC, 8) != 0 || !valid_state
            || term > 1 || size - SERIAL_HEADER > (size_t)PY_SSIZE_T_MAX)
        return bad_argument(c, F_DeSerializeFMUstate,
                            "the bytes are not a state serialised by this FMU binary");
    StateBox *box = calloc(1, sizeof *box);
    if (!box)
        return bad_argument(c, F_DeSerializeFMUstate, "out of memory");
    PyGILState_STATE gil = py.PyGILState_Ensure();
    free(c->last_error);
    c->last_error = NULL;
    PyObject *data = py.PyBytes_FromStringAndSize(serializedState + SERIAL_HEADER,
                                                  (Py_ssize_t)(size - SERIAL_HEADER));
    PyObject *obj = call_method(c->cls, "_fmu_state_from_bytes", tuple_of(1, data, NULL, NULL), 1);
    fmi2Status s = fmi2OK;
    if (!obj) {
        s = slave_failed(c, F_DeSerializeFMUstate);
        free(box);
    } else {
        drain_log(c);
        box->magic = STATE_MAGIC;
        box->obj = obj;
        box->state = st;
        box->wants_to_terminate = (int)term;
        box->last_time = last;
        *FMUstate = box;
    }
    py.PyGILState_Release(gil);
    return s;
}

/* ---- not provided (the modelDescription says so) -------------------------------------------- */

static fmi2Status not_provided(fmi2Component component, const char *name, const char *flag)
{
    Instance *c = component;
    if (!c || c->magic != INSTANCE_MAGIC)
        return fmi2Error;
    log_fmt(c, fmi2Error, "%s: not provided by this FMU (%s)", name, flag);
    return fmi2Error;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[])
{
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown;
    (void)dvUnknown;
    return not_provided(c, "fmi2GetDirectionalDerivative", "providesDirectionalDerivative=false");
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    (void)vr; (void)nvr; (void)order; (void)value;
    return not_provided(c, "fmi2SetRealInputDerivatives", "canInterpolateInputs=false");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{
    (void)vr; (void)nvr; (void)order; (void)value;
    return not_provided(c, "fmi2GetRealOutputDerivatives", "maxOutputDerivativeOrder=0");
}

/* ---- status ---------------------------------------------------------------------------------- */

fmi2Status fmi2GetStatus(fmi2Component component, const fmi2StatusKind s, fmi2Status *value)
{
    Instance *c = checked(component, F_GetStatus);
    if (!c)
        return fmi2Error;
    if (!value)
        return bad_argument(c, F_GetStatus, "value is NULL");
    (void)s;
    return fmi2Discard;               /* fmi2DoStep never returns fmi2Pending */
}

fmi2Status fmi2GetRealStatus(fmi2Component component, const fmi2StatusKind s, fmi2Real *value)
{
    Instance *c = checked(component, F_GetRealStatus);
    if (!c)
        return fmi2Error;
    if (!value)
        return bad_argument(c, F_GetRealStatus, "value is NULL");
    if (s != fmi2LastSuccessfulTime)
        return fmi2Discard;
    *value = c->last_time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component component, const fmi2StatusKind s, fmi2Integer *value)
{
    Instance *c = checked(component, F_GetIntegerStatus);
    if (!c)
        return fmi2Error;
    if (!value)
        return bad_argument(c, F_GetIntegerStatus, "value is NULL");
    (void)s;
    return fmi2Discard;               /* no integer status is defined for co-simulation */
}

fmi2Status fmi2GetBooleanStatus(fmi2Component component, const fmi2StatusKind s, fmi2Boolean *value)
{
    Instance *c = checked(component, F_GetBooleanStatus);
    if (!c)
        return fmi2Error;
    if (!value)
        return bad_argument(c, F_GetBooleanStatus, "value is NULL");
    if (s != fmi2Terminated)
        return fmi2Discard;
    *value = c->wants_to_terminate ? fmi2True : fmi2False;
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component component, const fmi2StatusKind s, fmi2String *value)
{
    Instance *c = checked(component, F_GetStringStatus);
    if (!c)
        return fmi2Error;
    if (!value)
        return bad_argument(c, F_GetStringStatus, "value is NULL");
    (void)s;
    return fmi2Discard;               /* fmi2PendingStatus: nothing is ever pending */
}
