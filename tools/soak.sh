#!/usr/bin/env bash
# Soak of the supervised vehicle set (not in CI): `ldvnav up` on a long drive, sped up, with
# every service's RSS, CPU, open file descriptors and shared-memory mappings sampled once a
# minute of wall time (and once at the start). Prints one CSV row per process per sample and,
# at the end, the change of each figure per process between the second sample (after start-up)
# and the last.
#
#   tools/soak.sh [MINUTES] [SPEED] [SCENARIO] [SENSORS]
#
# Defaults: 10 minutes at 20× real time on the replica drive (config/scenarios/paper-2018.toml,
# 2.2 h, so 6.6 minutes at 20×; pick SPEED ≤ 13 for 10 full minutes of driving). The set runs
# in its own domain; its logs and recording go to a temporary directory that is removed at the
# end unless KEEP=1. Needs target/release/ldvnav (cargo build --release -p ldvnav).
set -euo pipefail
cd "$(dirname "$0")/.."
minutes="${1:-10}"
speed="${2:-20}"
scenario="${3:-config/scenarios/paper-2018.toml}"
sensors="${4:-config/sensors/paper-2018.toml}"
every_s="${SAMPLE_S:-60}"
# The build cargo made (CARGO_TARGET_DIR if set, as cargo itself reads it).
bin="${CARGO_TARGET_DIR:-$PWD/target}/release/ldvnav"
case "$bin" in /*) ;; *) bin="$PWD/$bin" ;; esac
[ -x "$bin" ] || { echo "soak.sh: build first: cargo build --release -p ldvnav" >&2; exit 2; }

work="$(mktemp -d /tmp/ldvnav-soak.XXXXXX)"
domain="soak-$$"
cfg="$work/set.toml"
config_dir="$PWD/config"
sed -e "s|\"--speed\", \"1\"|\"--speed\", \"$speed\"|g" \
    -e "s|\${config_dir}/scenarios/endless.toml|$PWD/$scenario|g" \
    -e "s|\${config_dir}/sensors/paper-2018.toml|$PWD/$sensors|g" \
    -e "s|\${config_dir}/../out/\${domain}|$work|g" \
    -e "s|^log_dir = .*|log_dir = \"$work\"|" \
    -e "s|\${config_dir}|$config_dir|g" \
    -e "s|binary = \"ldvnav\"|binary = \"$bin\"|" \
    config/vehicle.toml >"$cfg"

"$bin" up --quiet --domain "$domain" --config "$cfg" 2>"$work/up.log" &
up_pid=$!
cleanup() {
  kill -TERM "$up_pid" 2>/dev/null || true
  wait "$up_pid" 2>/dev/null || true
  [ "${KEEP:-0}" = 1 ] && echo "kept $work" >&2 || rm -rf "$work"
}
trap cleanup EXIT

# pid of each service from `ldvnav ctl status` (service pid state ...).
services() { "$bin" ctl --domain "$domain" status 2>/dev/null | awk 'NR > 1 && $2 ~ /^[0-9]+$/ {print $1, $2}'; }

ticks=$(getconf CLK_TCK)
declare -A last_cpu
sample() {
  local t_s=$1
  while read -r id pid; do
    [ -r "/proc/$pid/stat" ] || continue
    local rss_kib cpu fds shm
    rss_kib=$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status")
    # utime + stime (fields 14, 15 after the command name).
    cpu=$(sed 's/^.*) //' "/proc/$pid/stat" | awk '{print $12 + $13}')
    fds=$(ls "/proc/$pid/fd" 2>/dev/null | wc -l)
    shm=$(awk '$6 ~ /^\/dev\/shm\// {print $6}' "/proc/$pid/maps" 2>/dev/null | sort -u | wc -l)
    local key="$id/$pid" cpu_pct="-"
    if [ -n "${last_cpu[$key]:-}" ]; then
      cpu_pct=$(awk -v a="${last_cpu[$key]}" -v b="$cpu" -v hz="$ticks" -v dt="$every_s" \
        'BEGIN {printf "%.1f", 100 * (b - a) / hz / dt}')
    fi
    last_cpu[$key]=$cpu
    echo "$t_s,$id,$pid,$rss_kib,$cpu_pct,$fds,$shm"
  done < <(services)
}

# Wait for the set.
for _ in $(seq 100); do
  [ "$(services | wc -l)" -ge 5 ] && break
  sleep 0.2
done
echo "t_s,service,pid,rss_kib,cpu_pct,fds,shm_files" | tee "$work/soak.csv"
start=$(date +%s)
for ((m = 0; m <= minutes * 60 / every_s; m++)); do
  # Not in a pipe: sample keeps each process's last CPU time between calls.
  sample $(( $(date +%s) - start )) >"$work/rows"
  tee -a "$work/soak.csv" <"$work/rows"
  kill -0 "$up_pid" 2>/dev/null || { echo "soak.sh: the set ended early" >&2; break; }
  [ "$m" -lt $(( minutes * 60 / every_s )) ] && sleep "$every_s"
done
shm_total=$(ls /dev/shm | grep -c "^ldvnav_${domain}_" || true)
echo "# /dev/shm files of the domain at the end: $shm_total"
echo "# change per process from the second sample to the last (rss_kib, fds, shm_files):"
awk -F, 'NR > 1 {k = $2 "/" $3; n[k]++; if (n[k] == 2) {r0[k] = $4; f0[k] = $6; s0[k] = $7; t0[k] = $1}
         r1[k] = $4; f1[k] = $6; s1[k] = $7; t1[k] = $1}
         END {for (k in r1) if (n[k] >= 3) printf "# %-22s rss %+d KiB over %d s (%+.0f KiB/min), fds %+d, shm %+d\n",
              k, r1[k] - r0[k], t1[k] - t0[k], (r1[k] - r0[k]) * 60 / (t1[k] - t0[k]), f1[k] - f0[k], s1[k] - s0[k]}' \
  "$work/soak.csv"
