/*
 * A plain FMI 2.0 co-simulation master in C, as a user's tool would be: dlopen the FMU binary,
 * instantiate, step, free, dlclose. Nothing Python-specific: no LD_PRELOAD, no extra calls.
 *
 *   c_host cycles BINARY RESOURCE_URI GUID IN_VR IN_VALUE OUT_VR N H CYCLES
 *       CYCLES times: load, instantiate, initialise, N steps of H holding the input, terminate,
 *       free, unload; prints "cycle C step K OUT".
 *   c_host loop CBIN CURI CGUID CY CU PBIN PURI PGUID PU PY N H T0
 *       the controller (input y CY, output u CU) and the plant (input u PU, output y PY) in a
 *       Gauss-Seidel loop from T0: each step the controller takes the plant's y, then the plant
 *       the controller's u; prints "step K y Y u U".
 * Exit status: 0 done, 2 dlopen failed, 3 a symbol is missing, 4 an FMI call failed.
 */
#define _POSIX_C_SOURCE 200809L
#include <dlfcn.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef void *fmi2Component;
typedef unsigned int fmi2ValueReference;
typedef double fmi2Real;
typedef int fmi2Boolean;
typedef const char *fmi2String;
typedef enum { fmi2OK, fmi2Warning, fmi2Discard, fmi2Error, fmi2Fatal, fmi2Pending } fmi2Status;
typedef enum { fmi2ModelExchange, fmi2CoSimulation } fmi2Type;
typedef struct {
    void (*logger)(void *, fmi2String, fmi2Status, fmi2String, fmi2String, ...);
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void (*stepFinished)(void *, fmi2Status);
    void *componentEnvironment;
} fmi2CallbackFunctions;

typedef struct {
    void *lib;
    fmi2Component (*instantiate)(fmi2String, fmi2Type, fmi2String, fmi2String,
                                 const fmi2CallbackFunctions *, fmi2Boolean, fmi2Boolean);
    fmi2Status (*setup)(fmi2Component, fmi2Boolean, fmi2Real, fmi2Real, fmi2Boolean, fmi2Real);
    fmi2Status (*enter)(fmi2Component);
    fmi2Status (*exit_init)(fmi2Component);
    fmi2Status (*terminate)(fmi2Component);
    fmi2Status (*set_real)(fmi2Component, const fmi2ValueReference[], size_t, const fmi2Real[]);
    fmi2Status (*get_real)(fmi2Component, const fmi2ValueReference[], size_t, fmi2Real[]);
    fmi2Status (*do_step)(fmi2Component, fmi2Real, fmi2Real, fmi2Boolean);
    void (*free_instance)(fmi2Component);
    fmi2Component c;
} Fmu;

static void logger(void *env, fmi2String name, fmi2Status status, fmi2String category,
                   fmi2String message, ...)
{
    char text[8192];
    va_list args;
    (void)env;
    va_start(args, message);
    vsnprintf(text, sizeof text, message, args);
    va_end(args);
    printf("log %s status=%d [%s] %s\n", name, (int)status, category ? category : "", text);
}

static const fmi2CallbackFunctions CALLBACKS = {logger, calloc, free, NULL, NULL};

static void *sym(void *lib, const char *name)
{
    void *f = dlsym(lib, name);
    if (!f) {
        printf("missing symbol %s\n", name);
        exit(3);
    }
    return f;
}

#define LOAD(f, field, name) (*(void **)&(f)->field = sym((f)->lib, name))

static void load(Fmu *f, const char *binary)
{
    f->lib = dlopen(binary, RTLD_NOW | RTLD_LOCAL);
    if (!f->lib) {
        printf("dlopen failed: %s\n", dlerror());
        exit(2);
    }
    LOAD(f, instantiate, "fmi2Instantiate");
    LOAD(f, setup, "fmi2SetupExperiment");
    LOAD(f, enter, "fmi2EnterInitializationMode");
    LOAD(f, exit_init, "fmi2ExitInitializationMode");
    LOAD(f, terminate, "fmi2Terminate");
    LOAD(f, set_real, "fmi2SetReal");
    LOAD(f, get_real, "fmi2GetReal");
    LOAD(f, do_step, "fmi2DoStep");
    LOAD(f, free_instance, "fmi2FreeInstance");
}

#define CHECK(call, what) do { fmi2Status s_ = (call); \
    if (s_ != fmi2OK) { printf("%s returned status %d\n", what, (int)s_); exit(4); } } while (0)

static void start(Fmu *f, const char *name, const char *uri, const char *guid, double t0)
{
    f->c = f->instantiate(name, fmi2CoSimulation, guid, uri, &CALLBACKS, 0, 0);
    if (!f->c) {
        printf("fmi2Instantiate failed\n");
        exit(4);
    }
    CHECK(f->setup(f->c, 0, 0.0, t0, 0, 0.0), "fmi2SetupExperiment");
    CHECK(f->enter(f->c), "fmi2EnterInitializationMode");
    CHECK(f->exit_init(f->c), "fmi2ExitInitializationMode");
}

static void stop(Fmu *f)
{
    CHECK(f->terminate(f->c), "fmi2Terminate");
    f->free_instance(f->c);
    f->c = NULL;
}

static fmi2ValueReference vr_arg(const char *s) { return (fmi2ValueReference)strtoul(s, NULL, 10); }

static int cycles(char **a)
{
    const char *binary = a[0], *uri = a[1], *guid = a[2];
    fmi2ValueReference in_vr = vr_arg(a[3]), out_vr = vr_arg(a[5]);
    fmi2Real in_value = atof(a[4]), h = atof(a[7]);
    int n = atoi(a[6]), n_cycles = atoi(a[8]);
    for (int cycle = 1; cycle <= n_cycles; cycle++) {
        Fmu f;
        memset(&f, 0, sizeof f);
        load(&f, binary);
        start(&f, "c_host", uri, guid, 0.0);
        struct sigaction sa;          /* the host's Ctrl-C must still be the host's */
        if (sigaction(SIGINT, NULL, &sa) == 0)
            printf("cycle %d sigint %s\n", cycle, sa.sa_handler == SIG_DFL ? "default" : "changed");
        for (int k = 0; k < n; k++) {
            fmi2Real value;
            CHECK(f.set_real(f.c, &in_vr, 1, &in_value), "fmi2SetReal");
            CHECK(f.do_step(f.c, k * h, h, 1), "fmi2DoStep");
            CHECK(f.get_real(f.c, &out_vr, 1, &value), "fmi2GetReal");
            printf("cycle %d step %d %.17g\n", cycle, k + 1, value);
        }
        stop(&f);
        dlclose(f.lib);
    }
    printf("done\n");
    return 0;
}

static int loop(char **a)
{
    Fmu ctrl, plant;
    memset(&ctrl, 0, sizeof ctrl);
    memset(&plant, 0, sizeof plant);
    fmi2ValueReference c_y = vr_arg(a[3]), c_u = vr_arg(a[4]);
    fmi2ValueReference p_u = vr_arg(a[8]), p_y = vr_arg(a[9]);
    int n = atoi(a[10]);
    fmi2Real h = atof(a[11]), t0 = atof(a[12]);
    load(&ctrl, a[0]);
    load(&plant, a[5]);
    start(&ctrl, "controller", a[1], a[2], t0);
    start(&plant, "plant", a[6], a[7], t0);
    fmi2Real y, u;
    CHECK(plant.get_real(plant.c, &p_y, 1, &y), "fmi2GetReal(plant)");
    for (int k = 0; k < n; k++) {
        fmi2Real t = t0 + k * h;
        CHECK(ctrl.set_real(ctrl.c, &c_y, 1, &y), "fmi2SetReal(controller)");
        CHECK(ctrl.do_step(ctrl.c, t, h, 1), "fmi2DoStep(controller)");
        CHECK(ctrl.get_real(ctrl.c, &c_u, 1, &u), "fmi2GetReal(controller)");
        CHECK(plant.set_real(plant.c, &p_u, 1, &u), "fmi2SetReal(plant)");
        CHECK(plant.do_step(plant.c, t, h, 1), "fmi2DoStep(plant)");
        CHECK(plant.get_real(plant.c, &p_y, 1, &y), "fmi2GetReal(plant)");
        printf("step %d y %.17g u %.17g\n", k + 1, y, u);
    }
    stop(&ctrl);
    stop(&plant);
    dlclose(ctrl.lib);
    dlclose(plant.lib);
    printf("done\n");
    return 0;
}

int main(int argc, char **argv)
{
    if (argc == 11 && !strcmp(argv[1], "cycles"))
        return cycles(argv + 2);
    if (argc == 15 && !strcmp(argv[1], "loop"))
        return loop(argv + 2);
    fprintf(stderr, "usage: see the comment at the top of c_host.c\n");
    return 1;
}
