"""Sampler benchmark: time and mean risk of every sampler at nuScenes val scale.

    .venv/bin/python bench/bench_samplers.py [--agents 9041 --proposals 120 --k 10 --repeats 3]
                                             [--loop-agents 200] [--json out.json] [--quick]

Proposals are synthetic but realistic (sampling/synthetic.py: 12 members x 10 modes around
2-4 route modes, member-specific biases, softmax weights). All samplers run side by side in
one process on the same data and thread setting. The paper's Algorithm 1 run agent by agent
in a Python loop is timed on a subset (--loop-agents) and extrapolated linearly to all
agents (the loop's cost per agent does not depend on the number of agents). Risk is
E_q[minADE_k] (sampling.expected_risk), averaged over agents.

Paper mode and default mode run as configured by default (kernel="native": the fused C
kernels of sampling/adam_kernel.py and sampling/kmedian_kernel.py) and, for comparison, on
the eager torch path. Each kernel's one-off build (a C compiler run, once per process) is
timed separately and reported, with the loop / paper-mode and paper / default ratios also
given with the build time added to the faster side.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sampling import adam_kernel, expected_risk, get_sampler, kmedian_kernel  # noqa: E402
from sampling.paper import paper_loop, random_init  # noqa: E402
from sampling.synthetic import synthetic_proposals  # noqa: E402

MODES_PER_MEMBER = 10
PAPER = "MBRM paper mode (batched)"
PAPER_EAGER = "MBRM paper mode (batched, eager torch)"
DEFAULT = "MBRM default (ours)"
DEFAULT_EAGER = "MBRM default (ours, eager torch)"

# (row label, sampler name, options)
SAMPLERS = [
    (DEFAULT, "mbrm", {}),
    (DEFAULT_EAGER, "mbrm", {"kernel": "eager"}),
    ("MBRM default, 3 restarts, tol 1e-4", "mbrm", {"restarts": 3, "tol": 1e-4}),
    (PAPER, "mbrm", {"mode": "paper"}),
    (PAPER_EAGER, "mbrm", {"mode": "paper", "kernel": "eager"}),
    ("NMS+KMeans", "nms_kmeans", {}),
    ("KMeans", "kmeans", {}),
    ("Top-k", "topk", {}),
    ("Categorical", "categorical", {}),
    ("Uniform", "uniform", {}),
]


def _time(fn, repeats: int):
    """Median wall and CPU (process) seconds over repeats, and the last output.

    On a shared machine wall time mostly measures the neighbours; with one torch thread the
    process CPU time is the cost of the work itself, so ratios are taken from CPU time."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return statistics.median(walls), statistics.median(cpus), out


def time_kernel_build(kernel=adam_kernel) -> dict:
    """A fresh build of a C kernel module (paper mode's by default, or kmedian_kernel):
    wall seconds and CPU seconds (this process plus the compiler's child processes)."""

    def cpu() -> float:
        child = resource.getrusage(resource.RUSAGE_CHILDREN)
        return time.process_time() + child.ru_utime + child.ru_stime

    wall, start = time.perf_counter(), cpu()
    built = kernel.build(rebuild=True)
    return {
        "available": built.lib is not None,
        "wall_seconds": time.perf_counter() - wall,
        "cpu_seconds": cpu() - start,
        "error": built.error,
    }


def run_benchmark(
    agents: int = 9041,
    proposals: int = 120,
    k: int = 10,
    repeats: int = 3,
    loop_agents: int = 200,
    seed: int = 0,
    log=print,
    threads: int | None = None,
) -> dict:
    """Run every sampler once per repeat on the same synthetic set; return a results dict.
    `threads` sets torch's CPU threads first (on a shared machine 1 thread times the work,
    2 threads mostly time the waiting)."""
    if threads:
        torch.set_num_threads(threads)
    if proposals % MODES_PER_MEMBER:
        raise ValueError(f"--proposals must be a multiple of {MODES_PER_MEMBER} (members x modes)")
    traj, weight = synthetic_proposals(
        agents, proposals // MODES_PER_MEMBER, MODES_PER_MEMBER, seed=seed
    )
    build = time_kernel_build(adam_kernel)
    default_build = time_kernel_build(kmedian_kernel)
    for name, b in (("paper", build), ("default", default_build)):
        log(
            f"{name} native kernel build: wall {b['wall_seconds']:.2f} s "
            f"cpu {b['cpu_seconds']:.2f} s"
            + ("" if b["available"] else f" (unavailable: {b['error']})")
        )
    rows, risks = [], {}
    for label, name, options in SAMPLERS:
        sampler = get_sampler(name, seed=seed, **options)
        wall, cpu, selection = _time(lambda s=sampler: s(traj, weight, k), repeats)
        risk = expected_risk(selection.traj, traj, weight)
        risks[label] = risk
        rows.append(
            {
                "method": label,
                "sampler": name,
                "options": options,
                "wall_seconds": wall,
                "cpu_seconds": cpu,
                "mean_risk": float(risk.mean()),
                "timed_agents": agents,
            }
        )
        log(f"{label:40s} wall {wall:9.2f} s  cpu {cpu:9.2f} s  risk {float(risk.mean()):.4f}")

    # Algorithm 1 agent by agent, on a subset, from the same initialisation as paper mode.
    n = min(loop_agents, agents)
    init = random_init(traj[:n], weight[:n], k, seed)
    paper_loop(
        traj[:1], weight[:1], k, steps=2, init=init[:1]
    )  # warm-up: torch.optim's lazy imports
    wall, cpu, loop_traj = _time(
        lambda: paper_loop(traj[:n], weight[:n], k, seed=seed, init=init), 1
    )
    loop_risk = expected_risk(loop_traj, traj[:n], weight[:n])
    scale = agents / n
    loop = {
        "method": f"Paper Alg. 1, per-agent loop (timed on {n} agents, x{scale:.1f})",
        "sampler": "paper_loop",
        "options": {},
        "wall_seconds": wall * scale,
        "cpu_seconds": cpu * scale,
        "mean_risk": float(loop_risk.mean()),
        "timed_agents": n,
    }
    rows.insert(next(i for i, r in enumerate(rows) if r["method"] == PAPER), loop)
    log(f"paper loop ({n} agents): wall {wall:.2f} s cpu {cpu:.2f} s -> x{scale:.1f} extrapolated")

    by = {r["method"]: r for r in rows}
    paper, eager = by[PAPER], by[PAPER_EAGER]
    ours, ours_eager = by[DEFAULT], by[DEFAULT_EAGER]
    paper_risk, our_risk = risks[PAPER], risks[DEFAULT]
    summary = {
        "loop_over_batched_paper": loop["cpu_seconds"] / paper["cpu_seconds"],
        "paper_over_default": paper["cpu_seconds"] / ours["cpu_seconds"],
        "paper_over_default_eager": paper["cpu_seconds"] / ours_eager["cpu_seconds"],
        "paper_over_default_with_build": paper["cpu_seconds"]
        / (ours["cpu_seconds"] + default_build["cpu_seconds"]),
        "default_eager_over_default": ours_eager["cpu_seconds"] / ours["cpu_seconds"],
        "default_eager_risk_minus_default_risk": float(
            risks[DEFAULT_EAGER].mean() - our_risk.mean()
        ),
        "loop_over_batched_paper_wall": loop["wall_seconds"] / paper["wall_seconds"],
        "paper_over_default_wall": paper["wall_seconds"] / ours["wall_seconds"],
        "loop_over_batched_paper_with_build": loop["cpu_seconds"]
        / (paper["cpu_seconds"] + build["cpu_seconds"]),
        "loop_over_batched_paper_eager": loop["cpu_seconds"] / eager["cpu_seconds"],
        "paper_eager_over_paper": eager["cpu_seconds"] / paper["cpu_seconds"],
        "paper_eager_over_default": eager["cpu_seconds"] / ours["cpu_seconds"],
        "paper_eager_over_default_eager": eager["cpu_seconds"] / ours_eager["cpu_seconds"],
        "paper_eager_risk_minus_paper_risk": float(risks[PAPER_EAGER].mean() - paper_risk.mean()),
        "default_risk_minus_paper_risk": float(our_risk.mean() - paper_risk.mean()),
        "fraction_agents_default_le_paper": float((our_risk <= paper_risk + 1e-6).float().mean()),
        "loop_subset_risk": float(loop_risk.mean()),
        "batched_paper_risk_on_loop_subset": float(paper_risk[:n].mean()),
    }
    return {
        "config": {
            "agents": agents,
            "proposals": proposals,
            "k": k,
            "T": traj.shape[2],
            "repeats": repeats,
            "loop_agents": n,
            "seed": seed,
            "torch_threads": torch.get_num_threads(),
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
        },
        "kernel_build": build,
        "default_kernel_build": default_build,
        "rows": rows,
        "summary": summary,
    }


EVALUATE_SAMPLERS = [
    ("uniform", {}),
    ("categorical", {}),
    ("topk", {}),
    ("kmeans", {}),
    ("nms_kmeans", {}),
    ("mbrm", {}),
    ("mbrm", {"ordered": True}),
    ("mbrm", {"mode": "paper"}),
    ("mbrm", {"mode": "paper", "kernel": "eager"}),
    ("oracle", {}),
]


def evaluate_scale(
    agents: int = 812, proposals: int = 120, ks=(1, 5, 10), seed: int = 0, log=print
) -> list[dict]:
    """CPU and wall seconds of one call of each sampler at evaluate.py's scale (the demo
    world's val agents), per k."""
    traj, weight = synthetic_proposals(
        agents, proposals // MODES_PER_MEMBER, MODES_PER_MEMBER, seed=seed
    )
    rows = []
    for name, options in EVALUATE_SAMPLERS:
        sampler = get_sampler(name, seed=seed, **options)
        sampler(traj[:8], weight[:8], max(ks))  # warm-up
        row = {"sampler": name, "options": options}
        for k in ks:
            wall, cpu, _ = _time(lambda s=sampler, k=k: s(traj, weight, k), 1)
            row[f"cpu_k{k}"], row[f"wall_k{k}"] = cpu, wall
        rows.append(row)
        log(f"{name} {options}: " + ", ".join(f"k={k} {row[f'cpu_k{k}']:.3f} s" for k in ks))
    return rows


def evaluate_markdown(rows: list[dict], agents: int, ks=(1, 5, 10)) -> str:
    lines = [
        f"Evaluate scale: {agents} agents x 120 proposals, one call per k, "
        f"{torch.get_num_threads()} torch thread(s); CPU seconds (wall)",
        "",
        "| sampler | options | " + " | ".join(f"k={k}" for k in ks) + " |",
        "|---|---|" + "---:|" * len(ks),
    ]
    for r in rows:
        cells = " | ".join(f"{r[f'cpu_k{k}']:.3f} ({r[f'wall_k{k}']:.3f})" for k in ks)
        lines.append(f"| {r['sampler']} | {r['options'] or ''} | {cells} |")
    return "\n".join(lines)


def markdown(result: dict) -> str:
    cfg, s, build = result["config"], result["summary"], result["kernel_build"]
    default_build = result["default_kernel_build"]
    lines = [
        f"Samplers, {cfg['agents']} agents x {cfg['proposals']} proposals, k={cfg['k']}, T={cfg['T']}, "
        f"{cfg['torch_threads']} torch thread(s), median of {cfg['repeats']} repeat(s); "
        "ratios from process CPU time",
        "",
        "| method | CPU time (s) | wall time (s) | mean E_q[minADE_k] |",
        "|---|---:|---:|---:|",
    ]
    lines += [
        f"| {r['method']} | {r['cpu_seconds']:.2f} | {r['wall_seconds']:.2f} | {r['mean_risk']:.4f} |"
        for r in result["rows"]
    ]
    lines += [
        "",
        f"- per-agent loop / batched paper mode: {s['loop_over_batched_paper']:.1f}x CPU time "
        f"({s['loop_over_batched_paper_wall']:.1f}x wall); "
        f"{s['loop_over_batched_paper_with_build']:.1f}x CPU with the kernel build added "
        f"({build['cpu_seconds']:.2f} s CPU, {build['wall_seconds']:.2f} s wall"
        + ("" if build["available"] else f"; unavailable: {build['error']}")
        + ")",
        f"- per-agent loop / batched paper mode on the eager torch path: "
        f"{s['loop_over_batched_paper_eager']:.1f}x CPU time (native kernel "
        f"{s['paper_eager_over_paper']:.1f}x faster than eager; risk eager - native "
        f"{s['paper_eager_risk_minus_paper_risk']:+.4f})",
        f"- batched paper mode (native) / default mode (native): {s['paper_over_default']:.1f}x "
        f"CPU time ({s['paper_over_default_wall']:.1f}x wall); "
        f"{s['paper_over_default_with_build']:.1f}x CPU with the default kernel's build added "
        f"({default_build['cpu_seconds']:.2f} s CPU, {default_build['wall_seconds']:.2f} s wall"
        + ("" if default_build["available"] else f"; unavailable: {default_build['error']}")
        + ")",
        f"- batched paper mode (native) / default mode (eager torch): "
        f"{s['paper_over_default_eager']:.1f}x CPU time (default kernel "
        f"{s['default_eager_over_default']:.1f}x faster than eager; risk eager - native "
        f"{s['default_eager_risk_minus_default_risk']:+.4f}); eager paper mode / default mode: "
        f"{s['paper_eager_over_default']:.1f}x CPU time",
        f"- default risk - paper risk: {s['default_risk_minus_paper_risk']:+.4f} "
        f"(default <= paper on {100 * s['fraction_agents_default_le_paper']:.1f}% of agents)",
        f"- loop subset: loop risk {s['loop_subset_risk']:.4f} vs batched paper mode "
        f"{s['batched_paper_risk_on_loop_subset']:.4f} on the same agents and initialisation",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=9041)
    parser.add_argument("--proposals", type=int, default=120)
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--loop-agents", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--threads", type=int, default=None, help="torch threads (default: torch's)"
    )
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument(
        "--quick", action="store_true", help="small sizes: 256 agents, 1 repeat, 8 loop agents"
    )
    parser.add_argument(
        "--evaluate-scale",
        action="store_true",
        help="instead: time each sampler once per k = 1, 5, 10 at 812 agents (evaluate.py)",
    )
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    if args.evaluate_scale:
        agents = 812 if args.agents == 9041 else args.agents
        rows = evaluate_scale(agents, args.proposals, seed=args.seed, log=log)
        print(evaluate_markdown(rows, agents))
        if args.json:
            _write_json(args.json, {"threads": torch.get_num_threads(), "rows": rows})
        return 0
    if args.quick:
        args.agents, args.repeats, args.loop_agents = 256, 1, 8
    result = run_benchmark(
        args.agents,
        args.proposals,
        args.k,
        args.repeats,
        args.loop_agents,
        args.seed,
        log=log,
    )
    print(markdown(result))
    if args.json:
        _write_json(args.json, result)
    return 0


def _write_json(path: Path, data: dict) -> None:
    """Atomic: a temp file in the same folder, then a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=path.parent, delete=False, suffix=".tmp") as f:
        json.dump(data, f, indent=2)
    os.replace(f.name, path)


if __name__ == "__main__":
    raise SystemExit(main())
