"""The exported controller as an FMI 2.0 co-simulation FMU (binary and sources).

The FMU wraps the generated float64 C (:mod:`ehra.deploy.csource`) in the FMI 2.0
C API (:data:`WRAPPER`, written here once for every controller) and is built with the
machine's C compiler. Variables:

* inputs ``theta, p1, p2, r, r1, r2, r3`` (:data:`ehra.deploy.trace.INPUTS`);
* output ``u``: the pump speed command [rad/s];
* parameters: ``theta0`` (the encoder angle before the first sample) and every scalar
  parameter of the export (gains and rig-derived constants), fixed, settable before
  initialisation; array parameters (observer gain, Q-filter taps, fuzzy surfaces) stay
  those of the export.

Timing: ``fmi2DoStep(t, h)`` takes the inputs set at ``t``, runs ``h / dt`` controller
periods (``h`` a whole multiple of the export's sample time ``dt``, else an error) and
leaves in ``u`` the command of the last one, held over the step: with ``h = dt`` (the
``DefaultExperiment`` step), ``u`` after ``doStep(t_k, dt)`` is the command of sample
``k``. ``fmi2Reset`` returns to the initial state with the same parameters.

The archive holds ``binaries/<platform>/<id>.so`` (the binary built here) and
``sources/`` (every ``.c``/``.h`` and the FMI headers, listed in ``<SourceFiles>``) so
that a host on another platform can compile it (``fmpy compile``).
"""

from __future__ import annotations

import dataclasses
import platform
import shutil
import tempfile
import uuid
import zipfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from .. import __version__
from ..errors import EhraError
from .build import compile_shared
from .csource import generate
from .trace import INPUTS

__all__ = ["FmuError", "build_fmu", "fmu_variables", "WRAPPER", "platform_dir"]


class FmuError(EhraError, RuntimeError):
    """The controller FMU could not be built."""


def platform_dir() -> str:
    system = {"Linux": "linux", "Darwin": "darwin", "Windows": "win"}.get(platform.system(), platform.system().lower())
    bits = "64" if platform.architecture()[0] == "64bit" else "32"
    return system + bits


def _fmi_headers() -> Path:
    import fmpy

    return Path(fmpy.__file__).parent / "c-code"


def _unit_of(tree, path_names: list) -> str | None:
    """The unit declared on the dataclass field along ``path_names`` (``param(..., unit)``)."""
    obj, unit = tree, None
    for key in path_names:
        if not dataclasses.is_dataclass(obj):
            return None
        fields = {f.name: f for f in dataclasses.fields(obj)}
        if key not in fields:
            return None
        unit = fields[key].metadata.get("unit")
        obj = getattr(obj, key)
    return unit


def _fmi_unit(unit: str | None) -> str | None:
    if not unit or unit == "-":
        return None
    return unit.replace(" ", ".").replace("^", "")


def fmu_variables(res, src):
    """``[(name, vr, kind, causality, variability, start, unit, description, c_lvalue)]``:
    the FMU's variables (``kind`` Real / Integer / Boolean)."""
    import jax

    out = []
    vr = 0
    for name, unit, doc in INPUTS:
        out.append((name, vr, "Real", "input", "continuous", 0.0, unit, doc, f"inst->in.{name}"))
        vr += 1
    out.append(("u", vr, "Real", "output", "discrete", 0.0, "rad/s", "pump speed command", "inst->u"))
    vr += 1
    out.append(("theta0", vr, "Real", "parameter", "fixed", 0.0, "rad", "encoder angle before the first sample",
                "inst->theta0"))
    vr += 1
    # units from the params dataclasses (cparams leaves, then the rig's)
    paths = {}
    for path, _ in jax.tree_util.tree_flatten_with_path(res.cparams)[0]:
        names = [getattr(p, "name", None) for p in path]
        from .trace import _ident

        paths[_ident(path)] = (res.cparams, names)
    crig = res.rig
    for path, _ in jax.tree_util.tree_flatten_with_path(crig)[0]:
        from .trace import _ident

        paths["rig_" + _ident(path)] = (crig, [getattr(p, "name", None) for p in path])
    for name, shape, dtype, value in src.params:
        if shape:
            continue
        kind = "Real" if dtype.kind == "f" else ("Boolean" if dtype == np.bool_ else "Integer")
        tree, names = paths.get(name, (None, []))
        unit = _fmi_unit(_unit_of(tree, names)) if tree is not None and None not in names else None
        out.append((name, vr, kind, "parameter", "fixed", value.item(), unit if kind == "Real" else None,
                    "controller parameter (as exported)", f"inst->params.{name}"))
        vr += 1
    return out


def _units_xml(variables) -> str:
    units = sorted({v[6] for v in variables if v[6]})
    return "\n".join(f'    <Unit name={quoteattr(u)}/>' for u in units)


def model_description(model_id, res, variables, dt, sources, guid) -> str:
    def start(kind, v):
        if kind == "Real":
            return repr(float(v))
        if kind == "Boolean":
            return "true" if v else "false"
        return str(int(v))

    svs = []
    index = {}
    for i, (name, vr, kind, caus, var, st, unit, doc, _) in enumerate(variables, start=1):
        index[name] = i
        initial = ' initial="exact"' if caus == "output" else ""
        attrs = f' unit={quoteattr(unit)}' if unit else ""
        svs.append(
            f'    <ScalarVariable name={quoteattr(name)} valueReference="{vr}" causality="{caus}" '
            f'variability="{var}"{initial} description={quoteattr(doc)}>\n'
            f'      <{kind}{attrs} start="{start(kind, st)}"/>\n    </ScalarVariable>'
        )
    files = "\n".join(f'      <File name="{f}"/>' for f in sources)
    what = f"{res.controller} controller" + (f" of rig {res.rig_name}" if res.rig_name else "")
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="{model_id}" guid="{{{guid}}}"
  description={quoteattr(what + ", generated by ehra export-controller from the traced JAX step")}
  generationTool="ehra {__version__}" variableNamingConvention="flat" numberOfEventIndicators="0">
  <CoSimulation modelIdentifier="{model_id}" canHandleVariableCommunicationStepSize="true"
    canBeInstantiatedOnlyOncePerProcess="false" canNotUseMemoryManagementFunctions="false"
    canGetAndSetFMUstate="false" canSerializeFMUstate="false" providesDirectionalDerivative="false">
    <SourceFiles>
{files}
    </SourceFiles>
  </CoSimulation>
  <UnitDefinitions>
{_units_xml(variables)}
  </UnitDefinitions>
  <DefaultExperiment startTime="0.0" stopTime="10.0" stepSize="{dt!r}"/>
  <ModelVariables>
{chr(10).join(svs)}
  </ModelVariables>
  <ModelStructure>
    <Outputs>
      <Unknown index="{index['u']}" dependencies=""/>
    </Outputs>
  </ModelStructure>
</fmiModelDescription>
"""


#: The FMI 2.0 co-simulation wrapper (``@P@``: the generated prefix, ``@ID@``: the model
#: identifier, ``@GUID@``, ``@DT@``; the variable accessors are filled in per export).
WRAPPER = r"""/* FMI 2.0 co-simulation wrapper of @P@ (generated by ehra export-controller). */
#include <string.h>
#include <math.h>
#include "fmi2Functions.h"
#include "@P@.h"

typedef struct {
    @P@_params params;
    @P@_state state;
    @P@_inputs in;
    double u;
    double theta0;
    double time;
    int initialised;
    fmi2CallbackFunctions cb;
    fmi2String name;
} Instance;

static const double SAMPLE_TIME = @DT@;

static void logmsg(Instance *inst, fmi2Status st, const char *msg) {
    if (inst->cb.logger) inst->cb.logger(inst->cb.componentEnvironment, inst->name, st, "logError", msg);
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cats[]) {
    (void)c; (void)on; (void)n; (void)cats; return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String location,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging) {
    (void)location; (void)visible; (void)logging;
    if (!cb || !cb->allocateMemory) return NULL;
    if (type != fmi2CoSimulation || !guid || strcmp(guid, "{@GUID@}") != 0) {
        if (cb->logger) cb->logger(cb->componentEnvironment, name, fmi2Error, "logError",
                                   "fmi2Instantiate: expected co-simulation and this FMU's GUID");
        return NULL;
    }
    Instance *inst = (Instance *)cb->allocateMemory(1, sizeof(Instance));
    if (!inst) return NULL;
    memset(inst, 0, sizeof(Instance));
    inst->cb = *cb;
    inst->name = name;
    inst->params = @P@_default_params;
    return inst;
}

void fmi2FreeInstance(fmi2Component c) {
    Instance *inst = (Instance *)c;
    if (inst && inst->cb.freeMemory) inst->cb.freeMemory(inst);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol, fmi2Real start,
                               fmi2Boolean stopDef, fmi2Real stop) {
    (void)tolDef; (void)tol; (void)stopDef; (void)stop;
    ((Instance *)c)->time = start;
    return fmi2OK;
}
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Instance *inst = (Instance *)c;
    @P@_init(&inst->state, &inst->params, inst->theta0);
    inst->initialised = 1;
    return fmi2OK;
}
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) {
    Instance *inst = (Instance *)c;
    @P@_reset(&inst->state, inst->theta0);
    inst->u = 0.0;
    return fmi2OK;
}

static double *real_ref(Instance *inst, fmi2ValueReference vr) {
    switch (vr) {
@REAL_CASES@
    default: return NULL;
    }
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    Instance *inst = (Instance *)c;
    for (size_t i = 0; i < n; ++i) {
        double *p = real_ref(inst, vr[i]);
        if (!p) { logmsg(inst, fmi2Error, "fmi2GetReal: unknown value reference"); return fmi2Error; }
        v[i] = *p;
    }
    return fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    Instance *inst = (Instance *)c;
    for (size_t i = 0; i < n; ++i) {
        double *p = real_ref(inst, vr[i]);
        if (!p || vr[i] == @VR_U@) { logmsg(inst, fmi2Error, "fmi2SetReal: not settable"); return fmi2Error; }
        if (inst->initialised && vr[i] > @VR_LAST_INPUT@) {
            logmsg(inst, fmi2Error, "fmi2SetReal: a parameter is fixed after initialisation"); return fmi2Error;
        }
        *p = v[i];
    }
    return fmi2OK;
}
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
    Instance *inst = (Instance *)c;
    for (size_t i = 0; i < n; ++i) {
        switch (vr[i]) {
@INT_GET@
        default: logmsg(inst, fmi2Error, "fmi2GetInteger: unknown value reference"); return fmi2Error;
        }
    }
    return fmi2OK;
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) {
    Instance *inst = (Instance *)c;
    if (inst->initialised && n) { logmsg(inst, fmi2Error, "fmi2SetInteger: parameters are fixed after initialisation"); return fmi2Error; }
    for (size_t i = 0; i < n; ++i) {
        switch (vr[i]) {
@INT_SET@
        default: logmsg(inst, fmi2Error, "fmi2SetInteger: unknown value reference"); return fmi2Error;
        }
    }
    return fmi2OK;
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
    Instance *inst = (Instance *)c;
    for (size_t i = 0; i < n; ++i) {
        switch (vr[i]) {
@BOOL_GET@
        default: logmsg(inst, fmi2Error, "fmi2GetBoolean: unknown value reference"); return fmi2Error;
        }
    }
    return fmi2OK;
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) {
    Instance *inst = (Instance *)c;
    if (inst->initialised && n) { logmsg(inst, fmi2Error, "fmi2SetBoolean: parameters are fixed after initialisation"); return fmi2Error; }
    for (size_t i = 0; i < n; ++i) {
        switch (vr[i]) {
@BOOL_SET@
        default: logmsg(inst, fmi2Error, "fmi2SetBoolean: unknown value reference"); return fmi2Error;
        }
    }
    return fmi2OK;
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) {
    (void)vr; (void)v; return n ? (logmsg((Instance *)c, fmi2Error, "no string variables"), fmi2Error) : fmi2OK;
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) {
    (void)vr; (void)v; return n ? (logmsg((Instance *)c, fmi2Error, "no string variables"), fmi2Error) : fmi2OK;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior) {
    Instance *inst = (Instance *)c;
    (void)noSetPrior;
    double m = h / SAMPLE_TIME;
    long steps = (long)floor(m + 0.5);
    if (steps < 1 || fabs(m - (double)steps) > 1e-9 * m) {
        logmsg(inst, fmi2Error, "fmi2DoStep: the step size must be a whole multiple of the sample time");
        return fmi2Error;
    }
    for (long i = 0; i < steps; ++i) inst->u = @P@_step(&inst->state, &inst->in);
    inst->time = t + h;
    return fmi2OK;
}
fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)s; logmsg((Instance *)c, fmi2Error, "unsupported"); return fmi2Error; }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { (void)s; logmsg((Instance *)c, fmi2Error, "unsupported"); return fmi2Error; }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)s; logmsg((Instance *)c, fmi2Error, "unsupported"); return fmi2Error; }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) { (void)s; (void)n; logmsg((Instance *)c, fmi2Error, "unsupported"); return fmi2Error; }
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) { (void)s; (void)b; (void)n; logmsg((Instance *)c, fmi2Error, "unsupported"); return fmi2Error; }
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s) { (void)b; (void)n; (void)s; logmsg((Instance *)c, fmi2Error, "unsupported"); return fmi2Error; }
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference a[], size_t na,
                                        const fmi2ValueReference b[], size_t nb, const fmi2Real dv[], fmi2Real df[]) {
    (void)a; (void)na; (void)b; (void)nb; (void)dv; (void)df; logmsg((Instance *)c, fmi2Error, "unsupported"); return fmi2Error;
}
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], const fmi2Real v[]) {
    (void)vr; (void)n; (void)o; (void)v; logmsg((Instance *)c, fmi2Error, "unsupported"); return fmi2Error;
}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], fmi2Real v[]) {
    (void)vr; (void)n; (void)o; (void)v; logmsg((Instance *)c, fmi2Error, "unsupported"); return fmi2Error;
}
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) { (void)c; (void)k; *v = fmi2OK; return fmi2OK; }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) {
    (void)k; *v = ((Instance *)c)->time; return fmi2OK;
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
"""


def wrapper_source(src, model_id, variables, guid, dt) -> str:
    reals = [v for v in variables if v[2] == "Real"]
    ints = [v for v in variables if v[2] == "Integer"]
    bools = [v for v in variables if v[2] == "Boolean"]
    text = WRAPPER
    for key, val in {
        "@REAL_CASES@": "\n".join(f"    case {v[1]}: return &{v[8]};" for v in reals),
        "@INT_GET@": "\n".join(f"        case {v[1]}: v[i] = (fmi2Integer){v[8]}; break;" for v in ints),
        "@INT_SET@": "\n".join(f"        case {v[1]}: {v[8]} = v[i]; break;" for v in ints),
        "@BOOL_GET@": "\n".join(f"        case {v[1]}: v[i] = {v[8]} ? fmi2True : fmi2False; break;" for v in bools),
        "@BOOL_SET@": "\n".join(f"        case {v[1]}: {v[8]} = v[i] ? 1 : 0; break;" for v in bools),
        "@VR_U@": str(next(v[1] for v in variables if v[0] == "u")),
        "@VR_LAST_INPUT@": str(len(INPUTS) - 1),
        "@P@": src.prefix, "@ID@": model_id, "@GUID@": guid, "@DT@": repr(float(dt)),
    }.items():
        text = text.replace(key, val)
    return text


def build_fmu(res, out) -> Path:
    """Build the controller FMU of ``res`` (:class:`ehra.deploy.export.Resolved`) at ``out``."""
    out = Path(out)
    src = generate(res.traced, "double", res.rig_name)
    model_id = src.prefix + "_controller"
    guid = str(uuid.uuid5(uuid.NAMESPACE_URL, "ehra:" + src.source + src.header))
    variables = fmu_variables(res, src)
    headers = _fmi_headers()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sources = tmp / "sources"
        sources.mkdir()
        for name, text in src.files.items():
            (sources / name).write_text(text)
        (sources / f"{model_id}_fmi2.c").write_text(wrapper_source(src, model_id, variables, guid, res.traced.dt))
        for h in ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"):
            shutil.copy(headers / h, sources / h)
        c_files = [f"{src.prefix}.c", f"{model_id}_fmi2.c"]
        binaries = tmp / "binaries" / platform_dir()
        binaries.mkdir(parents=True)
        suffix = {"linux": ".so", "darwin": ".dylib", "win": ".dll"}.get(platform_dir()[:-2], ".so")
        compile_shared([sources / f for f in c_files], binaries / (model_id + suffix), include=[sources])
        (tmp / "modelDescription.xml").write_text(
            model_description(model_id, res, variables, res.traced.dt, c_files, guid))
        part = out.with_name(out.name + ".part")
        with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as z:
            for f in sorted(tmp.rglob("*")):
                if f.is_file():
                    z.write(f, f.relative_to(tmp).as_posix())
        part.replace(out)
    return out
