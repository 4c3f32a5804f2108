#!/usr/bin/env bash
# Regenerate the bundled sample log and the benchmark logs (deterministic: same seed, same
# messages). Usage: datasets/regenerate.sh [sample|bench|all]   (default: sample)
# Benchmark logs go to out/logs/ (git-ignored). Uses the `vo-mrcl simulate` CLI when it is
# installed, otherwise the same call through the library (vo_mrcl.simulate.simulate).
set -euo pipefail
cd "$(dirname "$0")/.."
what="${1:-sample}"

# run SCENARIO OUT PROTOCOL SEED DETECTIONS(0|1) DURATION_S(or -) DROPOUT(or -)
run() {
    local scenario="$1" out="$2" protocol="$3" seed="$4" det="$5" duration="$6" dropout="$7"
    mkdir -p "$(dirname "$out")"
    rm -f "$out"
    if command -v vo-mrcl >/dev/null 2>&1 && vo-mrcl simulate --help >/dev/null 2>&1; then
        local args=(simulate "$scenario" --out "$out" --protocol "$protocol" --seed "$seed")
        [ "$det" = 1 ] && args+=(--detections-only)
        [ "$duration" != - ] && args+=(--duration "$duration")
        [ "$dropout" != - ] && args+=(--dropout "$dropout")
        vo-mrcl "${args[@]}"
    else
        python - "$scenario" "$out" "$protocol" "$seed" "$det" "$duration" "$dropout" <<'PY'
import sys
from vo_mrcl.scenario import load_scenario
from vo_mrcl.simulate import simulate
scenario, out, protocol, seed, det, duration, dropout = sys.argv[1:]
s = simulate(load_scenario(scenario), out, protocol=protocol, seed=int(seed),
             detections_only=det == "1",
             duration_s=None if duration == "-" else float(duration),
             dropout_fraction=None if dropout == "-" else float(dropout))
print(out, f"{s.duration_s:.1f} s", s.counts)
PY
    fi
    ls -l "$out"
}

if [ "$what" = sample ] || [ "$what" = all ]; then
    # The bundled sample (package data, so `vo-mrcl demo` works from any install): the paper's
    # static series (35 points x 6 captures, both robots) with PNG images, low read noise. ~7.0 MB, 340 s of log, ~25 s to generate on one core.
    run graphs/paper_two_robot_sample.toml vo_mrcl/data/sample_paper_static.mcap static 1 0 - -
fi

if [ "$what" = bench ] || [ "$what" = all ]; then
    # Detection-only logs (no images): fast to make and small.
    run graphs/paper_two_robot.toml out/logs/paper_static_det.mcap static 0 1 - -       # ~1.4 MB, 340 s
    run graphs/paper_two_robot.toml out/logs/paper_moving_det.mcap moving 0 1 60 -      # ~0.5 MB, 60 s
    run graphs/paper_two_robot.toml out/logs/paper_moving_dropout_det.mcap moving 0 1 120 0.3
    run graphs/large_room.toml out/logs/large_room_det.mcap moving 0 1 60 -             # 4 robots, 8 LEDs
    # Robustness (tools/bench_robust.py): drifting odometry, excursions, 30 % dropouts, 20 min.
    run graphs/robust_two_robot.toml out/logs/robust_two_20min_seed1.mcap moving 1 1 1200 -
    run graphs/robust_four_robot.toml out/logs/robust_four_20min_seed1.mcap moving 1 1 1200 -
    # tools/bench_time_offset.py (robust_two_robot.toml, 10 min, with and without a 100 ms camera
    # clock offset) and tools/bench_gnc.py (wrong-ID logs) simulate their logs from seeds.
    # Images for front-end benchmarks (low-noise sample settings: ~17 KB per image).
    run graphs/paper_two_robot_sample.toml out/logs/paper_moving_img.mcap moving 0 0 60 -
    # Images with the default (realistic) noise are ~1.05 MB each: 10 s = 210 MB.
    run graphs/paper_two_robot.toml out/logs/paper_moving_img_noisy.mcap moving 0 0 10 -
fi
