/* A plain FMI 2.0 co-simulation host in C, for memwing's FMUs.
 *
 * It knows nothing of Python or pythonfmu: it dlopens the binary of an unzipped FMU,
 * instantiates it with a logger callback, initializes it, sets inputs, steps it and reads
 * outputs, checking every status, then frees the instance and returns 0 from main.
 *
 *   host [--steps N] [--dp P] [--dlclose] [--keep] STRUCTURE_DIR [AERO_DIR]
 *
 * STRUCTURE_DIR is an unzipped MembraneStructure.fmu. Without AERO_DIR every panel gets the
 * pressure jump P (default 100 Pa) and the structure does N Newton iterations (default 5).
 * With AERO_DIR (an unzipped UniformPressure.fmu or VortexLattice.fmu) the host couples the
 * two Gauss-Seidel fashion: node positions to the aero FMU, one aero step, its dp to the
 * structure, one structure step. --dlclose unloads the binaries at the end (after freeing
 * the instances); --keep leaves the instances unfreed (a sloppy host). Value references,
 * GUID and model identifier come from modelDescription.xml.
 *
 * Output (stdout): one line "step K residual R iteration I" per structure step, then
 * "residual R", one "z K VALUE" line per node (K from 1) and "done". Values use %.17g.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* ------------------------------------------------------------ FMI 2.0 (fmi2Functions.h) */
typedef void *fmi2Component;
typedef void *fmi2ComponentEnvironment;
typedef unsigned int fmi2ValueReference;
typedef double fmi2Real;
typedef int fmi2Integer;
typedef int fmi2Boolean;
typedef const char *fmi2String;
#define fmi2True 1
#define fmi2False 0

typedef enum { fmi2OK, fmi2Warning, fmi2Discard, fmi2Error, fmi2Fatal, fmi2Pending } fmi2Status;
typedef enum { fmi2ModelExchange, fmi2CoSimulation } fmi2Type;

typedef void (*fmi2CallbackLogger)(fmi2ComponentEnvironment, fmi2String instanceName,
                                   fmi2Status, fmi2String category, fmi2String message, ...);
typedef void *(*fmi2CallbackAllocateMemory)(size_t, size_t);
typedef void (*fmi2CallbackFreeMemory)(void *);
typedef void (*fmi2StepFinished)(fmi2ComponentEnvironment, fmi2Status);

typedef struct {
    fmi2CallbackLogger logger;
    fmi2CallbackAllocateMemory allocateMemory;
    fmi2CallbackFreeMemory freeMemory;
    fmi2StepFinished stepFinished;
    fmi2ComponentEnvironment componentEnvironment;
} fmi2CallbackFunctions;

typedef fmi2Component (*fmi2InstantiateTYPE)(fmi2String, fmi2Type, fmi2String, fmi2String,
                                             const fmi2CallbackFunctions *, fmi2Boolean,
                                             fmi2Boolean);
typedef void (*fmi2FreeInstanceTYPE)(fmi2Component);
typedef fmi2Status (*fmi2SetupExperimentTYPE)(fmi2Component, fmi2Boolean, fmi2Real, fmi2Real,
                                              fmi2Boolean, fmi2Real);
typedef fmi2Status (*fmi2ComponentTYPE)(fmi2Component); /* Enter/ExitInitializationMode, Terminate */
typedef fmi2Status (*fmi2SetRealTYPE)(fmi2Component, const fmi2ValueReference *, size_t,
                                      const fmi2Real *);
typedef fmi2Status (*fmi2GetRealTYPE)(fmi2Component, const fmi2ValueReference *, size_t,
                                      fmi2Real *);
typedef fmi2Status (*fmi2GetIntegerTYPE)(fmi2Component, const fmi2ValueReference *, size_t,
                                         fmi2Integer *);
typedef fmi2Status (*fmi2DoStepTYPE)(fmi2Component, fmi2Real, fmi2Real, fmi2Boolean);

/* -------------------------------------------------------------------------- helpers */
static void die(const char *what) {
    fprintf(stderr, "host: %s\n", what);
    exit(2);
}

static void logger(fmi2ComponentEnvironment env, fmi2String instance, fmi2Status status,
                   fmi2String category, fmi2String message, ...) {
    va_list args;
    (void)env;
    fprintf(stderr, "[%s] status %d %s: ", instance ? instance : "?", (int)status,
            category ? category : "");
    va_start(args, message);
    vfprintf(stderr, message, args);
    va_end(args);
    fputc('\n', stderr);
}

static char *read_file(const char *path) {
    FILE *f = fopen(path, "rb");
    long n;
    char *text;
    if (!f) return NULL;
    fseek(f, 0, SEEK_END);
    n = ftell(f);
    fseek(f, 0, SEEK_SET);
    text = malloc((size_t)n + 1);
    if (!text || fread(text, 1, (size_t)n, f) != (size_t)n) die("cannot read modelDescription.xml");
    text[n] = '\0';
    fclose(f);
    return text;
}

/* value of attribute `name` in the element text [from, to); malloc'ed, or NULL */
static char *attribute(const char *from, const char *to, const char *name) {
    char key[64];
    const char *p = from;
    snprintf(key, sizeof key, " %s=\"", name);
    while ((p = strstr(p, key)) != NULL && p < to) {
        const char *start = p + strlen(key), *end = strchr(start, '"');
        char *value;
        if (!end) return NULL;
        value = malloc((size_t)(end - start) + 1);
        memcpy(value, start, (size_t)(end - start));
        value[end - start] = '\0';
        return value;
    }
    return NULL;
}

/* value reference of the ScalarVariable called `name`; exits if there is none */
static fmi2ValueReference vr_of(const char *xml, const char *name) {
    const char *p = xml;
    while ((p = strstr(p, "<ScalarVariable")) != NULL) {
        const char *end = strchr(p, '>');
        char *n = attribute(p, end, "name");
        if (n && strcmp(n, name) == 0) {
            char *vr = attribute(p, end, "valueReference");
            fmi2ValueReference value = (fmi2ValueReference)strtoul(vr ? vr : "", NULL, 10);
            if (!vr) die("a ScalarVariable without valueReference");
            free(n);
            free(vr);
            return value;
        }
        free(n);
        p = end;
    }
    fprintf(stderr, "host: no variable %s\n", name);
    exit(2);
}

/* value references of name[1..], as many as the model has */
static size_t array_vrs(const char *xml, const char *name, fmi2ValueReference **out) {
    size_t n = 0, cap = 16;
    char label[64];
    *out = malloc(cap * sizeof **out);
    for (;;) {
        char key[80];
        snprintf(label, sizeof label, "%s[%zu]", name, n + 1);
        snprintf(key, sizeof key, "name=\"%s\"", label);
        if (!strstr(xml, key)) break;
        if (n == cap) *out = realloc(*out, (cap *= 2) * sizeof **out);
        (*out)[n++] = vr_of(xml, label);
    }
    return n;
}

typedef struct {
    const char *dir;
    char *xml;
    void *dll;
    fmi2Component c;
    fmi2InstantiateTYPE instantiate;
    fmi2FreeInstanceTYPE freeInstance;
    fmi2SetupExperimentTYPE setupExperiment;
    fmi2ComponentTYPE enterInitializationMode, exitInitializationMode, terminate;
    fmi2SetRealTYPE setReal;
    fmi2GetRealTYPE getReal;
    fmi2GetIntegerTYPE getInteger;
    fmi2DoStepTYPE doStep;
} FMU;

static void *symbol(FMU *fmu, const char *name) {
    void *f = dlsym(fmu->dll, name);
    if (!f) {
        fprintf(stderr, "host: %s has no %s\n", fmu->dir, name);
        exit(2);
    }
    return f;
}

static void check(fmi2Status status, const char *call, const FMU *fmu) {
    if (status != fmi2OK) {
        fprintf(stderr, "host: %s of %s returned status %d\n", call, fmu->dir, (int)status);
        exit(3);
    }
}

static const fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};

static void load(FMU *fmu, const char *dir, const char *instance_name) {
    char path[4096], uri[4200];
    char *id, *guid;
    const char *cs;
    fmu->dir = dir;
    snprintf(path, sizeof path, "%s/modelDescription.xml", dir);
    fmu->xml = read_file(path);
    if (!fmu->xml) die("cannot open modelDescription.xml");
    cs = strstr(fmu->xml, "<CoSimulation");
    guid = attribute(fmu->xml, fmu->xml + strlen(fmu->xml), "guid");
    id = cs ? attribute(cs, strchr(cs, '>'), "modelIdentifier") : NULL;
    if (!guid || !id) die("no guid or CoSimulation modelIdentifier");
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", dir, id);
    fmu->dll = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!fmu->dll) die(dlerror());
    fmu->instantiate = (fmi2InstantiateTYPE)symbol(fmu, "fmi2Instantiate");
    fmu->freeInstance = (fmi2FreeInstanceTYPE)symbol(fmu, "fmi2FreeInstance");
    fmu->setupExperiment = (fmi2SetupExperimentTYPE)symbol(fmu, "fmi2SetupExperiment");
    fmu->enterInitializationMode = (fmi2ComponentTYPE)symbol(fmu, "fmi2EnterInitializationMode");
    fmu->exitInitializationMode = (fmi2ComponentTYPE)symbol(fmu, "fmi2ExitInitializationMode");
    fmu->terminate = (fmi2ComponentTYPE)symbol(fmu, "fmi2Terminate");
    fmu->setReal = (fmi2SetRealTYPE)symbol(fmu, "fmi2SetReal");
    fmu->getReal = (fmi2GetRealTYPE)symbol(fmu, "fmi2GetReal");
    fmu->getInteger = (fmi2GetIntegerTYPE)symbol(fmu, "fmi2GetInteger");
    fmu->doStep = (fmi2DoStepTYPE)symbol(fmu, "fmi2DoStep");

    snprintf(uri, sizeof uri, "file://%s/resources", dir);
    fmu->c = fmu->instantiate(instance_name, fmi2CoSimulation, guid, uri, &callbacks, fmi2False,
                              fmi2False);
    if (!fmu->c) die("fmi2Instantiate failed");
    check(fmu->setupExperiment(fmu->c, fmi2False, 0.0, 0.0, fmi2False, 0.0),
          "fmi2SetupExperiment", fmu);
    check(fmu->enterInitializationMode(fmu->c), "fmi2EnterInitializationMode", fmu);
    free(id);
    free(guid);
}

static void set_all(FMU *fmu, const fmi2ValueReference *vrs, size_t n, double value) {
    double *values = malloc(n * sizeof *values);
    size_t k;
    for (k = 0; k < n; k++) values[k] = value;
    check(fmu->setReal(fmu->c, vrs, n, values), "fmi2SetReal", fmu);
    free(values);
}

static void finish(FMU *fmu, int keep, int unload) {
    check(fmu->terminate(fmu->c), "fmi2Terminate", fmu);
    if (!keep) fmu->freeInstance(fmu->c);
    if (unload && !keep && dlclose(fmu->dll) != 0) die(dlerror());
    free(fmu->xml);
}

int main(int argc, char **argv) {
    int steps = 5, unload = 0, keep = 0, k, a;
    double dp = 100.0;
    const char *dirs[2] = {NULL, NULL};
    int ndirs = 0;
    FMU s, aero;
    fmi2ValueReference *dp_vr, *xyz_vr[3], *aero_xyz_vr[3], *aero_dp_vr, vr_residual, vr_iteration;
    size_t n_panels, n_nodes;
    double residual, *z, *buffer;

    for (a = 1; a < argc; a++) {
        if (strcmp(argv[a], "--steps") == 0 && a + 1 < argc) steps = atoi(argv[++a]);
        else if (strcmp(argv[a], "--dp") == 0 && a + 1 < argc) dp = atof(argv[++a]);
        else if (strcmp(argv[a], "--dlclose") == 0) unload = 1;
        else if (strcmp(argv[a], "--keep") == 0) keep = 1;
        else if (argv[a][0] != '-' && ndirs < 2) dirs[ndirs++] = argv[a];
        else die("usage: host [--steps N] [--dp P] [--dlclose] [--keep] STRUCTURE_DIR [AERO_DIR]");
    }
    if (ndirs == 0) die("usage: host [--steps N] [--dp P] [--dlclose] [--keep] STRUCTURE_DIR [AERO_DIR]");
    setvbuf(stdout, NULL, _IOLBF, 0);

    load(&s, dirs[0], "structure");
    n_panels = array_vrs(s.xml, "dp", &dp_vr);
    n_nodes = array_vrs(s.xml, "x", &xyz_vr[0]);
    if (array_vrs(s.xml, "y", &xyz_vr[1]) != n_nodes || array_vrs(s.xml, "z", &xyz_vr[2]) != n_nodes
        || n_panels == 0 || n_nodes == 0)
        die("not a MembraneStructure FMU");
    vr_residual = vr_of(s.xml, "residual");
    vr_iteration = vr_of(s.xml, "iteration");
    buffer = malloc((n_nodes > n_panels ? n_nodes : n_panels) * sizeof *buffer);
    if (ndirs == 1) set_all(&s, dp_vr, n_panels, dp);
    check(s.exitInitializationMode(s.c), "fmi2ExitInitializationMode", &s);

    if (ndirs == 2) {
        load(&aero, dirs[1], "aero");
        if (array_vrs(aero.xml, "dp", &aero_dp_vr) != n_panels) die("the aero FMU's dp differs");
        for (a = 0; a < 3; a++)
            if (array_vrs(aero.xml, a == 0 ? "x" : a == 1 ? "y" : "z", &aero_xyz_vr[a]) != n_nodes)
                die("the aero FMU's lattice differs");
        check(aero.exitInitializationMode(aero.c), "fmi2ExitInitializationMode", &aero);
    }

    for (k = 0; k < steps; k++) {
        fmi2Integer iteration;
        if (ndirs == 2) { /* Gauss-Seidel: positions to the aero FMU, its pressures back */
            for (a = 0; a < 3; a++) {
                check(s.getReal(s.c, xyz_vr[a], n_nodes, buffer), "fmi2GetReal", &s);
                check(aero.setReal(aero.c, aero_xyz_vr[a], n_nodes, buffer), "fmi2SetReal", &aero);
            }
            check(aero.doStep(aero.c, (double)k, 1.0, fmi2True), "fmi2DoStep", &aero);
            check(aero.getReal(aero.c, aero_dp_vr, n_panels, buffer), "fmi2GetReal", &aero);
            check(s.setReal(s.c, dp_vr, n_panels, buffer), "fmi2SetReal", &s);
        }
        check(s.doStep(s.c, (double)k, 1.0, fmi2True), "fmi2DoStep", &s);
        check(s.getReal(s.c, &vr_residual, 1, &residual), "fmi2GetReal", &s);
        check(s.getInteger(s.c, &vr_iteration, 1, &iteration), "fmi2GetInteger", &s);
        printf("step %d residual %.17g iteration %d\n", k + 1, residual, (int)iteration);
    }

    z = malloc(n_nodes * sizeof *z);
    check(s.getReal(s.c, xyz_vr[2], n_nodes, z), "fmi2GetReal", &s);
    printf("residual %.17g\n", residual);
    for (k = 0; k < (int)n_nodes; k++) printf("z %d %.17g\n", k + 1, z[k]);

    if (ndirs == 2) finish(&aero, keep, unload);
    finish(&s, keep, unload);
    printf("done\n");
    free(z);
    free(buffer);
    return 0;
}
