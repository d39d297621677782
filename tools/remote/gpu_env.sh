# Sourced by tools/remote/gpu_session.sh and tools/remote/gpu_eval.sh from the repository root. A bare GPU machine has the
# wheels but not this package, and `python tools/x.py` does not see the checkout: map mgwarp.kernels to kernels/
# as pyproject does, and put the checkout on the path.
(cd tools && python -c "import mgwarp.kernels" 2>/dev/null) || {
  [ -e mgwarp/kernels ] || ln -s ../kernels mgwarp/kernels
  export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
}
