#!/bin/bash
# Pack tamarl_jax's runtime dependencies (all but jax/jaxlib/numpy/scipy, which a GPU image has) into
# one xz tarball for a machine without package registries:
#
#     bash benchmarks/offline/pack_site.sh [PYTHON_VERSION=3.12] [OUT=.whl/site.tar.xz]
#
# There: mkdir -p /tmp/site && tar xJf site.tar.xz -C /tmp/site && export PYTHONPATH=/tmp/site:$PWD
# Versions are pyproject.toml's pins; their own dependencies float (no lock file exists for them).
# Test data, the MuJoCo studio/viewer and the Filament renderer are dropped to keep the file small
# (48 MB for Python 3.12, x86-64, 2026-12-16).
set -euo pipefail
PYV=${1:-3.12}
OUT=${2:-.whl/site.tar.xz}
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
pin() { grep -oE "\"$1==[^\"]+\"" "$ROOT/pyproject.toml" | head -1 | tr -d '"'; }
PINNED="$(pin mujoco) $(pin mujoco-mjx) $(pin flax) $(pin optax) $(pin chex) $(pin orbax-checkpoint) $(pin tyro)
        $(pin tqdm) $(pin tensorboardX) $(pin matplotlib)"
FLOATING="absl-py etils glfw websockets trimesh msgpack tensorstore rich pyyaml treescope toolz
          prometheus-client aiofiles protobuf humanize simplejson psutil uvloop docstring-parser typeguard
          markdown-it-py mdurl pygments fsspec importlib_resources zipp typing_extensions cycler fonttools
          kiwisolver pillow pyparsing python-dateutil six packaging contourpy cloudpickle"
SITE=$(mktemp -d)
python3 -m pip install -q --target "$SITE" --no-deps --only-binary=:all: --python-version "$PYV" \
  --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform manylinux1_x86_64 \
  $PINNED $FLOATING
cd "$SITE"
rm -rf mujoco/experimental mujoco/mjx/test_data mujoco/_render_filament* bin fontTools/*/tests
find . -name tests -type d -prune -exec rm -rf {} +
find . -name __pycache__ -prune -exec rm -rf {} +
cd - > /dev/null
mkdir -p "$(dirname "$OUT")"
tar cf - -C "$SITE" . | xz -T0 -6 > "$OUT"
rm -rf "$SITE"
ls -la "$OUT"
