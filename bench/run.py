"""Every benchmark of BENCHMARKS.md, one command.

    python bench/run.py [--root artifacts] [--repeats 3] [--quick] [--write BENCHMARKS.md]
    python bench/run.py --only samplers --write BENCHMARKS.md   # one section, spliced in
    python bench/run.py --only training --baseline ../old-checkout --write BENCHMARKS.md

Each step runs in its own process, so its peak memory (max RSS, from wait4)
is its own. Steps: world generation, preprocessing, training per family (throughput at
the demo's settings, side by side with --baseline, an older checkout, when given;
parameters at both scales; the official step), the numba kernels in the training step against
their torch references, the sampler table at nuScenes val scale, and evaluate.py on 4x_mixed
(needs the demo's members under --root; skipped with a note otherwise).
Results go to <root>/bench/results.json; --write renders the markdown file.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.bench_samplers import timing_table  # noqa: E402
from bench.bench_training import training_table  # noqa: E402
from common.markdown import table  # noqa: E402

CHILD = (
    "import importlib, json, sys; sys.path.insert(0, {repo!r}); "
    "m = importlib.import_module(sys.argv[1]); r = m.run_benchmark(**json.loads(sys.argv[2])); "
    "open(sys.argv[3], 'w').write(json.dumps(r, default=str))"
)


def machine() -> str:
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return (
        f"{model}, {len(os.sched_getaffinity(0))} cores, {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}, torch {torch.__version__} ({torch.get_num_threads()} threads)"
    )


def run_child(args: list[str]) -> tuple[int, float, float]:
    """Run a command; return (exit code, wall seconds, peak RSS in MiB)."""
    start = time.perf_counter()
    process = subprocess.Popen(args, cwd=REPO)
    _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    return process.returncode, time.perf_counter() - start, usage.ru_maxrss / 1024


def run_module(module: str, **kwargs) -> dict:
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as handle:
        out = Path(handle.name)
    code, seconds, peak = run_child(
        [sys.executable, "-c", CHILD.format(repo=str(REPO)), module, json.dumps(kwargs), str(out)]
    )
    if code != 0:
        raise SystemExit(f"bench/run.py: {module} failed (exit {code})")
    result = json.loads(out.read_text())
    out.unlink()
    result["_process"] = {"seconds": seconds, "peak_rss_mib": peak}
    return result


def bench_generation(repeats: int) -> dict:
    scratch = Path(tempfile.mkdtemp(prefix="bench-world-"))
    seconds, peaks = [], []
    try:
        for repeat in range(repeats):
            out = scratch / f"demo-{repeat}"
            code, wall, peak = run_child(
                [
                    sys.executable,
                    "-m",
                    "data.synthetic",
                    "--out",
                    str(out),
                    "--preset",
                    "demo",
                    "--seed",
                    "0",
                ]
            )
            if code != 0:
                raise SystemExit("bench/run.py: world generation failed")
            seconds.append(wall)
            peaks.append(peak)
            shutil.rmtree(out)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return {
        "seconds_median": statistics.median(seconds),
        "seconds": seconds,
        "peak_rss_mib": max(peaks),
    }


def collect(
    root: Path, repeats: int, sampler_repeats: int, quick: bool, steps, baseline: Path | None
) -> dict:
    results: dict = {
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "command": " ".join(["python bench/run.py", *sys.argv[1:]]),
    }
    if "generation" in steps:
        print("== world generation (demo preset)", flush=True)
        results["generation"] = bench_generation(repeats)
        print("== preprocessing (demo world, 2 workers)", flush=True)
        runs = [
            run_module("bench.bench_preprocess", preset="demo", workers=2, root=str(root))
            for _ in range(repeats)
        ]
        results["preprocess"] = {
            "runs": runs,
            "samples_per_second_median": statistics.median(r["samples_per_second"] for r in runs),
            "epoch_seconds_median": statistics.median(r["epoch_seconds"] for r in runs),
            "bytes_per_sample": runs[0]["bytes_per_sample"],
            "peak_rss_mib": max(r["_process"]["peak_rss_mib"] for r in runs),
        }
    if "training" in steps:
        print("== training: throughput at the demo's settings, both scales", flush=True)
        results["training"] = run_module(
            "bench.bench_training",
            root=str(root),
            baseline=str(baseline) if baseline else None,
            epochs=2 if quick else 3,
            repeats=1 if quick else repeats,
        )
    if "kernels" in steps:
        print("== numba kernels in the training step (PGP, LAformer)", flush=True)
        results["kernels"] = run_module(
            "bench.bench_kernels", root=str(root), steps=10 if quick else 30
        )
    if "samplers" in steps:
        print("== samplers at nuScenes val scale", flush=True)
        results["samplers"] = run_module(
            "bench.bench_samplers",
            agents=1000 if quick else 9041,
            proposals=120,
            k=10,
            repeats=1 if quick else sampler_repeats,
            loop_agents=20 if quick else 100,
            threads=1,
        )
    members = root / "members" / "pgp" / "deterministic" / "seed=3" / "member.yaml"
    skipped = {"skipped": f"no trained 4x_mixed members under {root} (run make demo first)"}
    if "evaluate" in steps:
        print("== evaluate.py ensemble=4x_mixed", flush=True)
        results["evaluate"] = skipped
        if members.exists():
            results["evaluate"] = run_module(
                "bench.bench_evaluate", root=str(root), repeats=1 if quick else repeats
            )
    if "predictor" in steps:
        print("== EnsemblePredictor latency (4x_mixed + MBRM, in memory)", flush=True)
        results["predictor"] = skipped
        if members.exists():
            results["predictor"] = run_module(
                "bench.bench_predictor", root=str(root), repeats=2 if quick else 5
            )
    return results


def _generation(results: dict) -> list[str]:
    g, p = results["generation"], results["preprocess"]
    first = p["runs"][0]
    rows = [
        [
            "generate the demo world",
            f"{g['seconds_median']:.1f} s (median of {len(g['seconds'])})",
            f"{g['peak_rss_mib']:.0f} MiB",
        ],
        [
            f"preprocess demo, 2 workers ({first['samples']} samples)",
            f"{p['samples_per_second_median']:.0f} samples/s (target >= 150)",
            f"{p['peak_rss_mib']:.0f} MiB main, {first['peak_rss_gb_worker'] * 1024:.0f} MiB per worker",
        ],
        ["cache size", f"{p['bytes_per_sample'] / 1e3:.1f} KB/sample (target <= 20)", ""],
        [
            "one demo train epoch from the cache",
            f"{p['epoch_seconds_median']:.1f} s (target < 10)",
            "",
        ],
    ]
    return ["## Synthetic world and preprocessing", "", table(["step", "result", "peak RSS"], rows)]


def _training(results: dict) -> list[str]:
    t = results["training"]
    this, *others = t["checkouts"]
    load = t.get("load_average")
    against = (
        f" and, side by side in the same run, the baseline checkout `{others[0]}` "
        f"(`--baseline`), alternating fits of the two"
        if others
        else " (no --baseline given: this commit alone)"
    )
    return [
        "## Training (demo settings, 1 thread; both scales)",
        "",
        f"Throughput: samples/s of each family's member as `make demo` trains it (its demo "
        f"settings: `demo.py`'s train.py overrides, trainer and batch), 1 torch thread, over "
        f"epochs 2-{t['epochs']} of a {t['epochs']}-epoch fit (an epoch from its start to its "
        f"last batch: loading, collate, forward, backward, step; not the validation or "
        f"checkpoints), median of {t['repeats']} fits each, for this commit{against}. The first "
        "epoch also builds the samples (once per process, reused by every later member of a "
        "demo lane). Parameters at `model.scale=demo` and `official`; the official step is "
        "one optimiser step of the official-scale member on a small demo-world batch, on CPU "
        "(`python bench/bench_training.py`)."
        + (
            f" The machine's 5-minute load average was {load[0]:.1f} before and {load[1]:.1f} "
            "after (2 cores)."
            if load
            else ""
        ),
        "",
        training_table(t),
        "",
        f"Peak RSS of the step: {t['_process']['peak_rss_mib']:.0f} MiB.",
    ]


def _kernels(results: dict) -> list[str]:
    k = results["kernels"]
    rows = [
        [
            r["family"],
            r["batch"],
            f"{r['numba_ms']:.1f}",
            f"{r['torch_ms']:.1f}",
            f"{r['ratio']:.3f}x",
            " to ".join(f"{q:.3f}" for q in (r["ratio_quartiles"][0], r["ratio_quartiles"][2])),
        ]
        for r in k["rows"]
    ]
    return [
        "## Numba kernels in the training step",
        "",
        "models/cpu_kernels.py (PGP's k-means rounds, LAformer's nearest lane vector) against "
        "their torch references (`models.layers.CPU_KERNELS = False`), on the same demo-world "
        f"batches in one process, {k['threads']} torch thread: one training step (forward, "
        "loss, backward, AdamW) each way per batch, alternating, from the same weights; "
        f"thread CPU time, medians over {k['rows'][0]['steps']} batches "
        "(`python bench/bench_kernels.py`). The values are the same bit for bit "
        "(tests/test_layers.py).",
        "",
        table(
            [
                "family",
                "batch",
                "step ms (numba)",
                "step ms (torch)",
                "ratio",
                "per-batch ratio, quartiles",
            ],
            rows,
            align="lrrrrr",
        ),
    ]


def _samplers(results: dict) -> list[str]:
    s = results["samplers"]
    cfg, summary, one = s["config"], s["summary"], s["numba_one_off"]
    pairs = summary["default_pairs_cpu_seconds"]
    per_pair = [slow / fast for fast, slow in pairs]
    return [
        "## Samplers at nuScenes val scale",
        "",
        f"{cfg['agents']} agents x {cfg['proposals']} proposals, k = {cfg['k']}, T = {cfg['T']}, "
        f"{cfg['torch_threads']} torch thread(s), median of {cfg['repeats']} repeat(s), each "
        f"sampler with the settings Table I uses ({cfg['settings']}). Risk is the expected "
        "minADE_k under the pooled distribution q. `mbrm` is our default solver, `mbrm_paper` "
        "the paper's Algorithm 1, both on numba (backend=auto on CPU) and on torch. The "
        f"per-agent loop is timed on {cfg['loop_agents']} agents and scaled to all.",
        "",
        timing_table(s),
        "",
        f"- default MBRM, numba over torch: {summary['default_torch_over_numba']:.1f}x CPU "
        f"(median of {len(pairs)} alternating calls of each, per pair "
        f"{min(per_pair):.1f} to {max(per_pair):.1f}x) at a risk difference of "
        f"{summary['default_torch_minus_numba_risk']:+.1e}; target >= 8x, |difference| <= 1e-4",
        f"- Algorithm 1, numba over torch: {summary['paper_torch_over_numba']:.1f}x CPU "
        f"(risk difference {summary['paper_torch_minus_numba_risk']:+.1e}); target >= 4x",
        f"- Algorithm 1 / default MBRM: {summary['paper_over_default_numba']:.1f}x on numba, "
        f"{summary['paper_over_default_torch']:.1f}x on torch; target >= 10x on each",
        f"- per-agent autograd loop / batched Algorithm 1 (numba): "
        f"{summary['loop_over_paper_numba']:.0f}x; target >= 50x",
        f"- numba's one-off costs, first call of a process (default / paper mode): "
        f"{one['cold']['default_wall']:.1f} / {one['cold']['paper_wall']:.1f} s wall with an "
        f"empty cache (compile), {one['cached']['default_wall']:.2f} / "
        f"{one['cached']['paper_wall']:.2f} s from the cache",
        f"- default risk - Algorithm 1 risk: {summary['default_risk_minus_paper_risk']:+.4f} "
        f"(default <= Algorithm 1 on {100 * summary['fraction_agents_default_le_paper']:.1f}% "
        "of agents)",
        f"- peak RSS of the step: {s['_process']['peak_rss_mib']:.0f} MiB",
    ]


def _evaluate(results: dict) -> list[str]:
    e = results["evaluate"]
    lines = ["## evaluate.py, Table I on 4x_mixed (demo world, 812 val agents)", ""]
    if "skipped" in e:
        return [*lines, f"Skipped: {e['skipped']}."]
    return lines + [
        f"{e['seconds_median']:.1f} s wall (median of {e['repeats']}: "
        f"{', '.join(f'{x:.1f}' for x in e['seconds'])}), peak RSS {e['peak_rss_mib']:.0f} MiB."
    ]


def _predictor(results: dict) -> list[str]:
    p = results.get("predictor", {"skipped": "not measured"})
    lines = ["## The ensemble as one predictor (EnsemblePredictor, 4x_mixed, MBRM default)", ""]
    if "skipped" in p:
        return [*lines, f"Skipped: {p['skipped']}."]
    rows = [
        [
            r["device"], r["batch"], f"{r['members_ms']:.1f}", f"{r['pool_ms']:.2f}",
            f"{r['sampler_ms']:.1f}", f"{r['total_ms']:.1f}", f"{100 * r['sampler_over_members']:.1f}%",
        ]
        for r in p["rows"]
    ]  # fmt: skip
    header = ["device", "batch", "members' forward ms", "pooling ms", "MBRM ms", "total ms"]
    return lines + [
        f"{p['members']} members, {p['proposals']} pooled proposals, k = 10, "
        f"{p['threads']} torch thread; per batch of val targets, medians of "
        f"{p['rows'][0]['repeats']} calls after a warm-up (`python bench/bench_predictor.py`).",
        "",
        table([*header, "MBRM / forward"], rows, align="lrrrrrr"),
        "",
        "- target: MBRM adds <= 10% to the members' forward time at batch 64 on CPU",
    ]


# Step -> the BENCHMARKS.md section it measures (results keys: the step and those it needs).
SECTIONS = {
    "generation": _generation,
    "training": _training,
    "kernels": _kernels,
    "samplers": _samplers,
    "evaluate": _evaluate,
    "predictor": _predictor,
}


def render(results: dict) -> str:
    lines = [
        "# Benchmarks",
        "",
        "Every number below comes from one command, `python bench/run.py --write BENCHMARKS.md`",
        "(or `make bench`), run on the code of this commit, unless a section names its own",
        "run (`--only`). Medians over repeats; the machines are shared, so ratios measured",
        "side by side in one run mean more than absolute times.",
        "",
        f"- Machine: {results['machine']}",
        f"- Date: {results['date']}",
        "- GPU: none was lent to the session that measured this file, so every number is CPU.",
    ]
    for section in SECTIONS.values():
        lines += ["", *section(results)]
    return "\n".join(lines) + "\n"


def splice(text: str, results: dict, steps: list[str]) -> str:
    """``text`` (a BENCHMARKS.md) with the sections of ``steps`` re-rendered from ``results``,
    each naming its own run."""
    for step in steps:
        title, *body = SECTIONS[step](results)
        body[1:1] = [
            f"Measured {results['date']} on {results['machine']}, by `"
            + results.get("command", f"python bench/run.py --only {step} --write BENCHMARKS.md")
            + "`.",
            "",
        ]
        start = text.index(title)
        end = text.find("\n## ", start + len(title))
        rest = text[end + 1 :] if end >= 0 else ""
        text = text[:start] + "\n".join([title, *body]) + "\n" + ("\n" + rest if rest else "")
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="artifacts", type=Path)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--sampler-repeats", type=int, default=1, help="repeats of the (minutes-long) sampler table"
    )
    parser.add_argument(
        "--quick", action="store_true", help="small sizes, one repeat (a smoke run)"
    )
    parser.add_argument(
        "--only",
        nargs="+",
        choices=list(SECTIONS),
        help="run only these steps; --write then replaces only their sections",
    )
    parser.add_argument(
        "--baseline", type=Path, help="an older checkout whose training throughput is timed too"
    )
    parser.add_argument("--write", type=Path, help="render the results into this markdown file")
    args = parser.parse_args()
    steps = args.only or list(SECTIONS)
    results = collect(
        args.root, args.repeats, args.sampler_repeats, args.quick, steps, args.baseline
    )
    out = (
        args.root
        / "bench"
        / ("results.json" if not args.only else f"results-{'-'.join(steps)}.json")
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=2, default=str))
    tmp.replace(out)
    if args.only:
        text = "\n\n".join("\n".join(SECTIONS[step](results)) for step in steps) + "\n"
        if args.write:
            text = splice(args.write.read_text(), results, steps)
    else:
        text = render(results)
    print(text)
    if args.write:
        tmp = args.write.with_suffix(".md.tmp")
        tmp.write_text(text)
        tmp.replace(args.write)


if __name__ == "__main__":
    main()
