#!/usr/bin/env bash
# Regenerates the gRPC stubs committed in src/fare_client/ (fare_pb2.py, fare_pb2.pyi,
# fare_pb2_grpc.py) from proto/fare/v1/fare.proto. Run it after every change to the proto and
# commit the result; tests/python checks that the committed stubs match the proto.
#   clients/python/generate.sh              # rewrites src/fare_client/
#   clients/python/generate.sh OUT_DIR      # writes the three files into OUT_DIR instead
#   PYTHON=.venv/bin/python clients/python/generate.sh
# Needs grpcio-tools at exactly GRPCIO_TOOLS below (the generated code names the versions it
# needs: grpcio >= that version, protobuf >= the protobuf it bundles; pyproject.toml pins both).
set -euo pipefail
GRPCIO_TOOLS=1.85.1
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
out=${1:-$here/src/fare_client}
PY=${PYTHON:-python3}
have=$("$PY" -c 'import importlib.metadata as m; print(m.version("grpcio-tools"))' 2>/dev/null || echo none)
if [[ $have != "$GRPCIO_TOOLS" ]]; then
  echo "generate.sh: needs grpcio-tools==$GRPCIO_TOOLS in $PY (found: $have):" >&2
  echo "  $PY -m pip install grpcio-tools==$GRPCIO_TOOLS" >&2
  exit 1
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$PY" -m grpc_tools.protoc -I"$repo/proto" --python_out="$tmp" --pyi_out="$tmp" \
  --grpc_python_out="$tmp" fare/v1/fare.proto
mkdir -p "$out"
cp "$tmp/fare/v1/fare_pb2.py" "$tmp/fare/v1/fare_pb2.pyi" "$out/"
# The service module imports the messages as the top-level package `fare.v1`; inside
# fare_client they are a sibling module. The descriptor keeps its name fare/v1/fare.proto.
sed -e 's/^from fare\.v1 import fare_pb2 as /from . import fare_pb2 as /' \
  "$tmp/fare/v1/fare_pb2_grpc.py" > "$out/fare_pb2_grpc.py"
grep -q '^from \. import fare_pb2 as ' "$out/fare_pb2_grpc.py" || {
  echo "generate.sh: the import rewrite in fare_pb2_grpc.py did not apply" >&2
  exit 1
}
echo "generate.sh: wrote fare_pb2.py, fare_pb2.pyi, fare_pb2_grpc.py into $out"
