"""XLA's CPU fusion emitters (its default) against its legacy ones: first calls and runs.

    python benchmarks/xla_emitters.py [--rounds 2] [--json PATH]

`XLA_FLAGS=--xla_cpu_use_fusion_emitters=false` makes XLA's CPU backend generate code
for its fusions with the legacy emitters. Per WHAT of `compile_times.py` (simulate: the
noise-free 10 s step test, Rodas5P; gradient: `tune`'s forward-mode gradient in 12
gains; sweep: 4 noisy, perturbed 10 s runs, Tsit5) and per round, one fresh worker
process with an empty compilation cache for each setting, the two alternating, in one
run: the first call (trace, lower, XLA) and the second call (the run alone). The test
suite, the library, the experiments and the other benchmarks all compile with XLA's
default; this script keeps the comparison as a record. Results differ at rounding
between the two (another code generator), and reverse mode through an adaptive solve
relies on its recomputed steps rounding as the forward pass did (`tests/test_gradients.py`).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import tempfile

from compile_times import WHATS, run_worker

SETTINGS = {
    "default": "--xla_cpu_use_fusion_emitters=true",
    "legacy": "--xla_cpu_use_fusion_emitters=false",
}


def measure(rounds: int) -> dict:
    """{what: {setting: [worker result per round]}}, the settings alternating."""
    out = {what: {name: [] for name in SETTINGS} for what in WHATS}
    base = os.environ.get("XLA_FLAGS", "")
    for r in range(rounds):
        for what in WHATS:
            order = list(SETTINGS) if r % 2 == 0 else list(SETTINGS)[::-1]
            for name in order:
                env = {**os.environ, "XLA_FLAGS": f"{base} {SETTINGS[name]}".strip()}
                with tempfile.TemporaryDirectory(prefix=f"gdsmc-xla-{what}-") as cache:
                    w = run_worker(what, cache, env=env)
                out[what][name].append(w)
                print(f"round {r} {what:<9} {name:<8} first {w['first_s']:6.2f} s, "
                      f"XLA {w['first'].get('backend', 0.0):5.2f} s, run {w['second_s']:.3f} s",
                      flush=True)  # fmt: skip
    return out


def table(out: dict) -> list[str]:
    rows = ["| what | first call, default | legacy | XLA compile, default | legacy | run, "
            "default | legacy |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for what, by in out.items():

        def med(name, f, by=by):
            return statistics.median(f(w) for w in by[name])

        cells = []
        for f, fmt in ((lambda w: w["first_s"], "{:.2f} s"),
                       (lambda w: w["first"].get("backend", 0.0), "{:.2f} s"),
                       (lambda w: w["second_s"], "{:.3f} s")):  # fmt: skip
            d, g = med("default", f), med("legacy", f)
            cells += [fmt.format(d), fmt.format(g) + f" ({g / d:.2f}x)"]
        rows.append(f"| {what} | " + " | ".join(cells) + " |")
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args(argv)
    out = measure(args.rounds)
    print("\nmedians over the rounds; (x): legacy / default\n")
    print("\n".join(table(out)))
    if args.json:
        args.json.write_text(json.dumps({"settings": SETTINGS, "runs": out}, indent=2))


if __name__ == "__main__":
    main()
