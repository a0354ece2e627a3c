#!/usr/bin/env bash
# Apply a named mmt delay scenario to a network interface with the kernel's netem qdisc.
#
#   deploy/tc-netem.sh [--dry-run] apply IFACE SCENARIO   replace IFACE's root qdisc by netem
#   deploy/tc-netem.sh [--dry-run] clear IFACE            remove a netem root qdisc from IFACE
#   deploy/tc-netem.sh show IFACE                         print IFACE's qdiscs
#
# SCENARIO is a name from `netem --list` (netem/scenarios/*.toml) or a scenario TOML file; its default
# link (delay, jitter and its distribution and correlation, Bernoulli or Gilbert-Elliott loss,
# duplication, reordering, rate) becomes netem arguments. netem delays what leaves IFACE only: apply it
# on the outbound interface of both hosts for a one-way delay D each way.
#
# What netem cannot do is said on stderr and left out: outages (schedule `tc qdisc change ... loss 100%`
# yourself), per-key rules (tc sees packets, not Zenoh keys), the relay's FIFO guarantee under jitter.
# netem's `reorder` sends a share of packets early instead of holding some back, so it only
# approximates the scenario's reordering. Beneath TCP (Zenoh's tcp/ and tls/ links) loss and reordering
# become retransmission delay, not lost messages; and a transport-level delay needs the Zenoh timeouts
# derived from it (deploy/README.md). The user-space relay (`netem` daemon) has none of these limits.
#
# Untested on a real qdisc: the kernel where this was written has no netem (sch_netem). The script
# refuses clearly when tc or the qdisc is missing.
#
# Environment: TC (default: tc), MMT_PYTHON (default: python3; a Python with mmt installed, to read the
# scenario), NETEM_LIMIT (netem queue limit in packets, default 100000: a long delay holds many packets).
# Exit codes: 0 done, 2 usage, 3 tc missing, 4 no netem qdisc in this kernel, 5 no such interface,
# 6 unknown or invalid scenario, 7 not permitted (needs root or CAP_NET_ADMIN), 1 any other tc failure.
set -euo pipefail

TC=${TC:-tc}
PY=${MMT_PYTHON:-python3}
LIMIT=${NETEM_LIMIT:-100000}
dry_run=0

usage() { sed -n '2,7p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 2; }
die() { local code=$1; shift; echo "tc-netem: $*" >&2; exit "$code"; }

need_tc() {
  command -v "$TC" >/dev/null 2>&1 || die 3 "'$TC' not found: install iproute2 (or set TC), or use the user-space relay (netem daemon)"
}

need_iface() {
  [[ -e /sys/class/net/$1 ]] || die 5 "no network interface '$1' (see: ip link)"
}

run_tc() {  # print (dry run) or run one tc command, turning its failures into clear refusals
  if ((dry_run)); then
    echo "$TC $*"
    return 0
  fi
  local err
  if ! err=$("$TC" "$@" 2>&1 >/dev/null); then
    case "$err" in
      *"qdisc kind is unknown"*|*"Unknown qdisc"*|*"No such file or directory"*)
        die 4 "this kernel has no netem qdisc (sch_netem): try 'modprobe sch_netem', or use the user-space relay (netem daemon). tc said: $err" ;;
      *"Operation not permitted"*)
        die 7 "not permitted: run as root (or with CAP_NET_ADMIN). tc said: $err" ;;
      *) die 1 "tc $* failed: $err" ;;
    esac
  fi
}

netem_args() {  # the scenario's default link as netem arguments (warnings on stderr)
  "$PY" - "$1" <<'PY'
import sys

try:
    from netem.scenario import BernoulliSpec, load_scenario
except ImportError as exc:
    sys.exit(f"cannot import mmt's netem package with this Python ({exc}); set MMT_PYTHON")
try:
    s = load_scenario(sys.argv[1])
except Exception as exc:
    print(exc, file=sys.stderr)
    sys.exit(6)


def ms(seconds: float) -> str:
    return f"{seconds * 1000:.6g}ms"


def pct(p: float) -> str:
    return f"{p * 100:.6g}%"


def warn(msg: str) -> None:
    print(f"tc-netem: {s.name}: {msg}", file=sys.stderr)


link = s.link
args = ["delay", ms(link.delay)]
if link.jitter > 0:
    args.append(ms(link.jitter))
    if link.jitter_correlation > 0:
        args.append(pct(link.jitter_correlation))
    if link.jitter_distribution != "uniform":  # netem's jitter is uniform unless told
        args += ["distribution", link.jitter_distribution]
    if link.fifo:
        warn("netem's jitter may reorder packets; the relay's fifo = true cannot be kept")
if link.loss is not None:
    if isinstance(link.loss, BernoulliSpec):
        args += ["loss", "random", pct(link.loss.probability)]
    else:
        ge = link.loss.build()  # netem gemodel: p (good->bad), r (bad->good), 1-h (loss when bad), 1-k (when good)
        args += ["loss", "gemodel", pct(ge.p), pct(ge.r), pct(ge.loss_bad), pct(ge.loss_good)]
if link.duplicate > 0:
    args += ["duplicate", pct(link.duplicate)]
if link.reorder is not None:
    args += ["reorder", pct(link.reorder.probability)]
    warn("netem's reorder sends packets early rather than holding them back by extra_delay")
if link.rate is not None:
    args += ["rate", f"{round(link.rate.bytes_per_second * 8)}bit"]
if link.outages:
    warn(f"{len(link.outages)} outage window(s) left out: netem has no schedule")
if s.rules:
    warn(f"{len(s.rules)} per-key rule(s) left out: tc does not see Zenoh keys")
print(" ".join(args))
PY
}

while [[ $# -gt 0 && $1 == --* ]]; do
  case "$1" in
    --dry-run) dry_run=1; shift ;;
    --help) usage ;;
    *) echo "tc-netem: unknown option $1" >&2; usage ;;
  esac
done
[[ $# -ge 2 ]] || usage
cmd=$1 iface=$2

case "$cmd" in
  apply)
    [[ $# -eq 3 ]] || usage
    ((dry_run)) || need_tc
    need_iface "$iface"
    set +e
    args=$(netem_args "$3")
    status=$?
    set -e
    ((status == 0)) || die 6 "cannot use scenario '$3'"
    # shellcheck disable=SC2086  # the netem arguments are words on purpose
    run_tc qdisc replace dev "$iface" root netem $args limit "$LIMIT"
    ((dry_run)) || echo "tc-netem: $iface: netem $args limit $LIMIT"
    ;;
  clear)
    [[ $# -eq 2 ]] || usage
    ((dry_run)) || need_tc
    need_iface "$iface"
    if ((dry_run)); then
      run_tc qdisc del dev "$iface" root
    elif "$TC" qdisc show dev "$iface" | grep -q "qdisc netem"; then
      run_tc qdisc del dev "$iface" root
      echo "tc-netem: $iface: netem removed"
    else
      echo "tc-netem: $iface: no netem qdisc to remove"
    fi
    ;;
  show)
    [[ $# -eq 2 ]] || usage
    need_tc
    need_iface "$iface"
    "$TC" qdisc show dev "$iface"
    ;;
  *) usage ;;
esac
