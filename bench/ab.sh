#!/bin/bash
# A/B of two checkouts, each with its own .venv, alternated round by round (bench/README.md).
#   bench/ab.sh lockstep BASE NEW ROUNDS          paper 300 ticks: simulate, run --group, run;
#                                                 trivial loops (--group): 1 x 3000 ticks,
#                                                 32 x 1000; wall / CPU s of each (the whole
#                                                 process tree), then new / base per command
#   bench/ab.sh realtime BASE NEW ROUNDS PERIOD TICKS [NCS RUN FLAGS...]
#                                                 soak.toml --group in real time: misses, steal
set -euo pipefail
kind=$1 base=$2 new=$3 rounds=$4
shift 4
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
exec 3>&2
"$new/.venv/bin/python" -c "import sys; sys.path.insert(0, '$new')
from pathlib import Path
from bench.bus import trivial_scenario
trivial_scenario(Path('$out/t1.toml'), 1, 3000)
trivial_scenario(Path('$out/t32.toml'), 32, 1000)"
# wall/CPU seconds of one command: bash's time counts every descendant that was waited for
one() {
  local t
  t=$( { TIMEFORMAT='%R %U %S'; time "$@" > /dev/null 2>&1 || echo "FAILED: $*" >&3; } 2>&1 )
  awk '{printf "%.2f/%.2f", $1, $2 + $3}' <<< "$t"
}
steal() { awk '/^cpu /{print $9, $2+$3+$4+$5+$6+$7+$8+$9}' /proc/stat; }
for r in $(seq "$rounds"); do
  if [ $((r % 2)) = 1 ]; then order="$base $new"; else order="$new $base"; fi
  for d in $order; do
    ncs="$d/.venv/bin/ncs"
    cd "$d"
    if [ "$kind" = lockstep ]; then
      tag=$([ "$d" = "$new" ] && echo new || echo base)
      echo "round $r $tag: simulate $(one "$ncs" simulate scenarios/paper.toml --ticks 300 \
        --csv "$out/s.csv")" \
        "group $(one "$ncs" run scenarios/paper.toml --ticks 300 --group --out "$out/g.mcap" \
        --no-progress)" \
        "processes $(one "$ncs" run scenarios/paper.toml --ticks 300 --out "$out/r.mcap" \
        --no-progress)" \
        "trivial1 $(one "$ncs" run "$out/t1.toml" --group --out "$out/t.mcap" --no-progress)" \
        "trivial32 $(one "$ncs" run "$out/t32.toml" --group --out "$out/t.mcap" --no-progress)" \
        | tee -a "$out/rounds.txt"
    else
      period=$1 ticks=$2
      read -r s0 t0 < <(steal)
      misses=$("$ncs" run scenarios/soak.toml --mode realtime --tick-period "$period" \
        --ticks "$ticks" --group --out "$out/rt.mcap" --no-progress "${@:3}" 2>&1 \
        | grep -o "deadline misses [0-9]*" || echo "deadline misses ?")
      read -r s1 t1 < <(steal)
      echo "round $r $d: $period s x $ticks ticks: $misses," \
        "steal $(( 100 * (s1 - s0) / (t1 - t0) )) %, load $(cut -d' ' -f1 /proc/loadavg)"
    fi
  done
done
if [ "$kind" = lockstep ]; then
  echo "base $base, new $new: new / base within each round"
  "$new/.venv/bin/python" - "$out/rounds.txt" <<'EOF'
import re
import statistics
import sys

rounds: dict[tuple[str, str], dict[str, tuple[float, float]]] = {}
for line in open(sys.argv[1]):
    r, tag, rest = re.match(r"round (\d+) (\w+): (.*)", line).groups()
    for name, wall, cpu in re.findall(r"(\w+) ([\d.]+)/([\d.]+)", rest):
        rounds.setdefault((name, r), {})[tag] = (float(wall), float(cpu))
for name in dict.fromkeys(n for n, _ in rounds):
    pairs = [v for (n, _), v in rounds.items() if n == name and len(v) == 2]
    out = []
    for i, what in ((0, "wall"), (1, "CPU")):
        q = [p["new"][i] / p["base"][i] for p in pairs]
        out.append(
            f"{what} {statistics.median(q):.2f} ({min(q):.2f}-{max(q):.2f}, lower in "
            f"{sum(x < 1 for x in q)} of {len(q)})"
        )
    print(f"  {name:10s} " + "; ".join(out))
EOF
fi
