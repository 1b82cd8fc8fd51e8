"""Per-inference cost of the estimator FMU against onnxruntime and torch, measured in one run.

- FMU: one ``fmi2DoStep`` that takes a sample, completes a window and runs the generated C network
  (called through ctypes directly, and through fmpy's wrapper);
- the same FMU call when no sample is due (what the call itself costs, without the inference);
- onnxruntime: ``InferenceSession.run`` on one window (batch 1) from Python, one thread (the baseline);
- torch: the same network rebuilt from the ONNX weights, ``forward`` on one window, one thread.

Goal of issue 4: the FMU at most half of onnxruntime's batch-1 latency.

Usage: ``python3 benchmarks/bench_estimator.py [--model PATH.onnx] [--n 20000] [--repeat 5]``
(default model: the shipped ``models/slip_mlp.onnx``, else a random paper-shaped MLP). Asserts nothing.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def best_per_call(fn, n: int, repeat: int) -> float:
    """Best (over ``repeat`` rounds) mean seconds per call of ``fn(i)`` over ``n`` calls."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        best = min(best, (time.perf_counter() - t0) / n)
    return best


def random_model(path: Path) -> Path:
    from optislip.estimator.onnx_model import mlp_to_onnx
    import onnx

    rng = np.random.default_rng(0)
    shapes = [(250, 100), (250, 250), (1, 250)]
    ws = [rng.normal(scale=1 / np.sqrt(s[1]), size=s).astype(np.float32) for s in shapes]
    bs = [rng.normal(scale=0.1, size=s[0]).astype(np.float32) for s in shapes]
    onnx.save(mlp_to_onnx(ws, bs, "relu", 50), str(path))
    return path


def torch_network(program):
    """The lowered program (estimator.codegen) as a torch module: an independent implementation."""
    import torch

    steps = []
    for s in program.steps:
        w = torch.from_numpy(s.weight.copy()) if s.weight is not None else None
        b = torch.from_numpy(s.bias.copy()) if s.bias is not None else None
        c = torch.from_numpy(s.const.copy()) if s.const is not None else None
        steps.append((s, w, b, c))
    unary = {"relu": torch.relu, "tanh": torch.tanh, "sigmoid": torch.sigmoid}
    binary = {"add": torch.add, "sub": torch.sub, "mul": torch.mul, "div": torch.div,
              "rsub": lambda x, c: c - x, "rdiv": lambda x, c: c / x}

    class Program(torch.nn.Module):
        def forward(self, x):
            t = {0: x}
            for s, w, b, c in steps:
                h = t[s.src]
                if s.kind == "dense":
                    h = h @ w + (b if b is not None else 0)
                elif s.kind == "binary":
                    h = binary[s.op](h, c)
                elif s.kind == "binary2":   # a single-element operand is (n, 1) and broadcasts per row
                    h = binary[s.op](h, t[s.src2])
                elif s.kind == "leaky_relu":
                    h = torch.nn.functional.leaky_relu(h, s.alpha)
                else:
                    h = unary[s.kind](h)
                t[s.dst] = h
            return t[program.output_tensor]

    return Program().eval()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None, help="ONNX model (default: the shipped one, else a random MLP)")
    p.add_argument("--n", type=int, default=20000, help="calls per round")
    p.add_argument("--repeat", type=int, default=5, help="rounds (the best is reported)")
    args = p.parse_args(argv)

    import onnxruntime as ort
    import torch
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    from optislip.cosim.export import export_estimator_fmu
    from optislip.estimator import codegen
    from optislip.models import DEFAULT_MODEL

    tmp = Path(tempfile.mkdtemp(prefix="bench-estimator-"))
    if args.model:
        model, label = Path(args.model), Path(args.model).name
    elif Path(DEFAULT_MODEL).is_file():
        model, label = Path(DEFAULT_MODEL), "shipped models/slip_mlp.onnx"
    else:
        model, label = random_model(tmp / "random_mlp.onnx"), "random paper-shaped MLP (no shipped model yet)"
    program = codegen.lower_model(model)
    width = program.n_inputs
    print(f"machine: {cpu_name()}, {os.cpu_count()} logical CPUs, {platform.platform()}")
    print(f"model: {label}: {'; '.join(program.summary())} ({program.n_parameters} parameters)")

    print("building the FMU ...", flush=True)
    fmu = export_estimator_fmu(model, tmp / "slip_estimator.fmu", 2, log=None)
    md = read_model_description(str(fmu))
    unz = extract(str(fmu), str(tmp / "unz"))
    vr = {v.name: v.valueReference for v in md.modelVariables}

    def instance(sample_period: float) -> FMU2Slave:
        s = FMU2Slave(guid=md.guid, unzipDirectory=unz, modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName=f"bench{sample_period}")
        s.instantiate()
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.setReal([vr["sample_period"]], [sample_period])
        if "hold_slip_spread" in vr:   # constant inputs make a static window: the network would not be run
            s.setReal([vr["hold_slip_spread"]], [0.0])
        s.exitInitializationMode()
        s.setReal([vr["v_meas"], vr["omega_meas"], vr["brake_torque"]], [50.0, 50.0 * 0.9 / 0.3, 3000.0])
        return s

    h = 1e-3
    candidates: dict[str, tuple] = {}  # name -> (function of the call index, calls per round)
    slaves = []
    for name, period in (("sample", h), ("idle", 10.0)):   # the longest sample_period (model.toml)
        s = instance(period)
        slaves.append(s)
        f = s.dll.fmi2DoStep
        f.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]
        f.restype = ctypes.c_int
        comp = s.component
        k = [0]
        for _ in range(width // 2 + 2):  # fill the window: from now on every step infers
            f(comp, k[0] * h, h, 1)
            k[0] += 1
        if name == "sample":
            fill = s.getInteger([vr["window_fill"]])[0]
            assert fill == width // 2 and s.getBoolean([vr["valid"]])[0], (fill, "window must be full")

        def raw(_i, f=f, comp=comp, k=k):
            f(comp, k[0] * h, h, 1)
            k[0] += 1

        def wrapped(_i, s=s, k=k):
            s.doStep(k[0] * h, h)
            k[0] += 1

        candidates[f"fmu_{name}_ctypes"] = (raw, args.n)
        if name == "sample":
            candidates["fmu_sample_fmpy"] = (wrapped, args.n)

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(model), opts, providers=["CPUExecutionProvider"])
    in_name = sess.get_inputs()[0].name
    x = np.random.default_rng(1).uniform(0, 1, (1, width)).astype(np.float32)
    feed = {in_name: x}
    candidates["onnxruntime"] = (lambda _i: sess.run(None, feed), args.n)

    torch.set_num_threads(1)
    net = torch_network(program)
    xt = torch.from_numpy(x)
    with torch.inference_mode():
        ref = sess.run(None, feed)[0].reshape(-1)
        assert np.allclose(net(xt).numpy().reshape(-1), ref, atol=1e-5), "torch rebuild differs from onnxruntime"
    candidates["torch"] = (lambda _i: net(xt), max(args.n // 4, 1000))

    # Rounds interleave the candidates, so a load change on a shared machine hits all of them alike.
    results = {name: float("inf") for name in candidates}
    with torch.inference_mode():
        for _ in range(args.repeat):
            for name, (fn, n) in candidates.items():
                results[name] = min(results[name], best_per_call(fn, n, 1))
    for s in slaves:
        s.terminate()
        s.freeInstance()

    base = results["onnxruntime"]
    print(f"\nper call, best of {args.repeat} rounds (lower is better); ratio = time / onnxruntime batch-1 time")
    rows = [("FMU doStep completing a window (ctypes)", "fmu_sample_ctypes"),
            ("FMU doStep completing a window (fmpy doStep)", "fmu_sample_fmpy"),
            ("FMU doStep, no sample due (ctypes): call overhead", "fmu_idle_ctypes"),
            ("onnxruntime InferenceSession.run, batch 1", "onnxruntime"),
            ("torch forward, batch 1", "torch")]
    for text, key in rows:
        print(f"  {text:<52} {results[key] * 1e6:9.2f} us   ratio {results[key] / base:6.3f}")
    net_only = results["fmu_sample_ctypes"] - results["fmu_idle_ctypes"]
    print(f"  {'inversion + window + C network (difference)':<52} {net_only * 1e6:9.2f} us   ratio "
          f"{net_only / base:6.3f}")
    goal = results["fmu_sample_ctypes"] / base
    print(f"\ngoal (FMU <= 0.5 x onnxruntime): {goal:.3f} -> {'met' if goal <= 0.5 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
