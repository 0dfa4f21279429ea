#!/usr/bin/env bash
# The fuzz campaign over every file reader (issue 10): AFL++ through cargo-afl on stable Rust.
#
#   scripts/fuzz.sh [MINUTES] [TARGET ...]     # default: 10 minutes for each of nodrift3r::readers::TARGETS
#
# Builds fuzz/ (instrumented, overflow and debug checks on), then runs one target at a time, seeded from
# fuzz/corpus/TARGET/, under a memory limit (an allocation the file does not justify is a crash) and a
# per-input timeout (a hang). Afterwards every crash and hang is minimised and the campaign reported:
# executions, time, crashes and hangs per target, in $FUZZ_OUT/report.txt. Exit status 1 when anything
# was found: copy each minimised file into fixtures/fuzz/TARGET/, where tests/fuzz_regressions.rs replays it.
#
# Needs `cargo install cargo-afl` (it builds AFL++ on first use). Environment: FUZZ_OUT (default fuzz/out),
# FUZZ_MEM_MB (afl-fuzz -m, default 1024), FUZZ_TIMEOUT_MS (afl-fuzz -t, default 1000), FUZZ_NICE (default 19),
# CARGO_TARGET_DIR (default fuzz/target).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
MINUTES=${1:-10}
shift || true
TARGETS=("$@")
if [ ${#TARGETS[@]} -eq 0 ]; then
  TARGETS=(ply cameras_json config_json safetensors colmap_txt colmap_bin transforms_json re10k probe)
fi
OUT=${FUZZ_OUT:-$ROOT/fuzz/out}
MEM=${FUZZ_MEM_MB:-1024}
TIMEOUT=${FUZZ_TIMEOUT_MS:-1000}
NICE=${FUZZ_NICE:-19}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$ROOT/fuzz/target}
BIN=$CARGO_TARGET_DIR/release/readers

(cd fuzz && nice -n "$NICE" cargo afl build --release)
mkdir -p "$OUT"
# no core_pattern or CPU governor changes here (shared machines): afl-fuzz is told not to insist on them
export AFL_NO_UI=1 AFL_SKIP_CPUFREQ=1 AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1 AFL_NO_AFFINITY=1

stat() { sed -n "s/^$1 *: *//p" "$2"; }
found=0
for t in "${TARGETS[@]}"; do
  [ -d "fuzz/corpus/$t" ] || { echo "no seed corpus fuzz/corpus/$t" >&2; exit 2; }
  echo "== $t: $MINUTES min"
  rm -rf "${OUT:?}/$t"
  nice -n "$NICE" cargo afl fuzz -i "fuzz/corpus/$t" -o "$OUT/$t" -m "$MEM" -t "$TIMEOUT" -V $((MINUTES * 60)) \
    -- "$BIN" "$t" > "$OUT/$t.log" 2>&1 || { echo "afl-fuzz failed on $t; see $OUT/$t.log" >&2; tail -20 "$OUT/$t.log" >&2; exit 2; }
  s=$OUT/$t/default/fuzzer_stats
  mkdir -p "$OUT/$t/minimised"
  n=0
  for f in "$OUT/$t"/default/crashes/id:* "$OUT/$t"/default/hangs/id:*; do
    [ -f "$f" ] || continue
    n=$((n + 1))
    kind=$(basename "$(dirname "$f")")
    nice -n "$NICE" cargo afl tmin -m "$MEM" -t "$TIMEOUT" -i "$f" -o "$OUT/$t/minimised/$kind-$n" -- "$BIN" "$t" \
      > /dev/null 2>&1 || cp "$f" "$OUT/$t/minimised/$kind-$n"
  done
  found=$((found + n))
  line="$t: $(stat execs_done "$s") executions in $(stat run_time "$s") s ($(stat execs_per_sec "$s")/s), \
corpus $(stat corpus_count "$s"), crashes $(stat saved_crashes "$s"), hangs $(stat saved_hangs "$s")"
  echo "$line" | tee -a "$OUT/report.txt"
  [ "$n" -eq 0 ] || echo "   minimised: $OUT/$t/minimised/" | tee -a "$OUT/report.txt"
done
[ "$found" -eq 0 ] || { echo "$found crash/hang input(s): add them to fixtures/fuzz/TARGET/" >&2; exit 1; }
