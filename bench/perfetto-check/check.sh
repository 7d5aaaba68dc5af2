#!/usr/bin/env bash
# Decodes a .perfetto-trace against Perfetto's official protos and fails
# when any field is unknown to them (protoc prints those by number), so a
# wrong field number or wire type in schemas/src/perfetto.rs shows up.
#
#   bench/perfetto-check/check.sh TRACE PROTOS_ROOT
#
# PROTOS_ROOT holds protos/perfetto/trace/trace.proto (the folder `protos`
# itself is taken too): a Perfetto checkout, or the source of a crate that
# ships the protos (perfetto_protos, perfetto-trace-proto) from the cargo
# registry. protoc is $PROTOC, else `protoc`, else `python3 -m
# grpc_tools.protoc` (pip install grpcio-tools).
#
# A sample trace of two processes (nested, zero-length and async slices,
# flows, args) comes from the writer's tests:
#
#   S2M2_PERFETTO_SAMPLE=/tmp/sample.perfetto-trace \
#       cargo test -p s2m2-schemas sample_trace_writes_for_protoc
set -euo pipefail
trace=${1:?a .perfetto-trace file}
root=${2:?the root of the Perfetto protos}
[ -f "$trace" ] || { echo "no file $trace" >&2; exit 2; }
if [ ! -f "$root/protos/perfetto/trace/trace.proto" ] &&
    [ -f "$root/perfetto/trace/trace.proto" ] && [ "$(basename "$root")" = protos ]; then
    root=$(dirname "$root")
fi
[ -f "$root/protos/perfetto/trace/trace.proto" ] ||
    { echo "no protos/perfetto/trace/trace.proto under $root" >&2; exit 2; }

if [ -n "${PROTOC:-}" ]; then
    read -r -a protoc <<<"$PROTOC"
elif command -v protoc >/dev/null; then
    protoc=(protoc)
elif python3 -c 'import grpc_tools' 2>/dev/null; then
    protoc=(python3 -m grpc_tools.protoc)
else
    echo "no protoc: set PROTOC, or pip install grpcio-tools" >&2
    exit 2
fi

out=$(mktemp)
trap 'rm -f "$out"' EXIT
"${protoc[@]}" -I "$root" --decode=perfetto.protos.Trace \
    protos/perfetto/trace/trace.proto <"$trace" >"$out"

if unknown=$(grep -nE '^\s*[0-9]+:' "$out"); then
    echo "fields unknown to the protos:" >&2
    echo "$unknown" | head -20 >&2
    exit 1
fi
packets=$(grep -c '^packet {' "$out" || true)
[ "$packets" -gt 0 ] || { echo "no packets" >&2; exit 1; }
count() { grep -cE "$1" "$out" || true; }
descriptors=$(count '^ *track_descriptor [{]')
begins=$(count '^ *type: TYPE_SLICE_BEGIN')
ends=$(count '^ *type: TYPE_SLICE_END')
flows=$(count '^ *(terminating_)?flow_ids:')
echo "ok: $packets packets, $descriptors track descriptors, $begins slice begins," \
    "$ends slice ends, $flows flow ids; every field is known to the protos"
