#!/usr/bin/env bash
# Regenerate the checked-in Python stubs from proto/gmflow/v1/refiner.proto.
# tests/test_proto_stubs.py fails when the checked-in stubs drift from the .proto.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
"$PY" -m grpc_tools.protoc -I proto --python_out=proto --pyi_out=proto --grpc_python_out=proto proto/gmflow/v1/refiner.proto
