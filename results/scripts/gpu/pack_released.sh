#!/usr/bin/env bash
# Packs the authors' released PyTorch code (github jianda-chen/AMBS) into the ignored folder .ref/ for a reference run
# on the GPU machine (scripts/gpu/gpu_released.sh). Nothing of it is committed: .ref/ is in .gitignore.
#   .ref/ambs/     the released code (git archive of the mirror's HEAD)
#   .ref/wheels/   Python 3.12 wheels it needs that the GPU machine lacks: gym 0.25.2 (built here, pure Python) and its
#                  cloudpickle / gym_notices, kornia 0.9.2 + kornia_rs (its random crop), termcolor (its logger; the
#                  GPU image lacks it, as session 25's first call found)
#   .ref/stubs/    a sitecustomize that restores numpy's removed aliases (np.int, np.float, np.bool8, used by its
#                  dmc2gym and by gym 0.25) and stands in for torch.utils.tensorboard (imported, used only with
#                  --save_tb), and empty torchvision / skimage modules (imported, used only for TensorBoard image
#                  grids and image-file backgrounds)
# usage: bash results/scripts/gpu/pack_released.sh GIT_DIR   (GIT_DIR: the mirror, e.g. from the `fetch` tool)
set -eu
git_dir=$1
rm -rf .ref && mkdir -p .ref/ambs .ref/wheels .ref/stubs/torchvision .ref/stubs/skimage
git --git-dir="$git_dir" archive HEAD | tar x -C .ref/ambs
git --git-dir="$git_dir" rev-parse HEAD > .ref/ambs/COMMIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --platform manylinux_2_28_x86_64 \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .ref/wheels kornia==0.9.2 kornia_rs==0.2.0 \
  cloudpickle gym_notices termcolor
python3 -m pip wheel -q --no-deps -w .ref/wheels gym==0.25.2
cat > .ref/stubs/sitecustomize.py <<'PY'
import sys
import types

import numpy as np

np.int, np.float, np.bool8 = int, float, np.bool_
tb = types.ModuleType("torch.utils.tensorboard")
tb.SummaryWriter = None
sys.modules["torch.utils.tensorboard"] = tb
PY
echo "utils = None" > .ref/stubs/torchvision/__init__.py
: > .ref/stubs/skimage/__init__.py
: > .ref/stubs/skimage/io.py
du -sh .ref; cat .ref/ambs/COMMIT
