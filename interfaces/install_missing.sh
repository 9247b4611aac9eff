#!/usr/bin/env bash
# Builds into the active virtual environment each interface package under interfaces/ that the
# environment cannot import, with colcon and the rosidl generators from PyPI. A full ROS 2 install
# has them all, and this script then does nothing.
#   usage: interfaces/install_missing.sh REQUIREMENTS_FILE BUILD_DIR
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
requirements=${1:?usage: $0 REQUIREMENTS_FILE BUILD_DIR}
build_dir=${2:?usage: $0 REQUIREMENTS_FILE BUILD_DIR}
prefix=${VIRTUAL_ENV:?activate the virtual environment first}

missing=() names=()
for package in "$here"/*/; do
  name=$(basename "$package")
  python -c "import $name" 2>/dev/null || { missing+=("$package"); names+=("$name"); }
done
if [ ${#missing[@]} -eq 0 ]; then
  echo "interfaces: the environment has them all"
  exit 0
fi
echo "interfaces: building ${names[*]} into $prefix"
python -m pip install --quiet -r "$requirements"

# The generator wheels' CMake exports name the Python and NumPy include folders of the machine the
# wheels were built on; point them at this environment's.
py_include=$(python -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
np_include=$(python -c 'import numpy; print(numpy.get_include())')
grep -rlE --include='*Export*.cmake' '/opt/python/cp[0-9]+-cp[0-9]+/' "$prefix/share" | xargs -r sed -i -E \
  -e "s#/opt/python/cp[0-9]+-cp[0-9]+/lib/python3\.[0-9]+/site-packages/numpy/_core/include#$np_include#g" \
  -e "s#/opt/python/cp[0-9]+-cp[0-9]+/include/python3\.[0-9]+#$py_include#g"

export AMENT_PREFIX_PATH="$prefix${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
colcon --log-base "$build_dir/log" build --base-paths "${missing[@]}" --build-base "$build_dir" \
  --install-base "$prefix" --merge-install --event-handlers console_cohesion- \
  --cmake-args -DBUILD_TESTING=OFF -DPython3_EXECUTABLE="$(command -v python)"
for name in "${names[@]}"; do
  python -c "import $name.msg" || { echo "interfaces: $name was built but does not import" >&2; exit 1; }
done
