# Sourced on the GPU machine in the second of the two set-up calls (results/scripts/gpu/pack_site.sh), after
# device_site_base.sh in call 1: joins the two parts, unpacks the whole site directory (warp included) into
# /tmp/site, the GL libraries into /, and sets the environment.
cp .wx2/* /tmp/wx/ && mkdir -p /tmp/site && cat /tmp/wx/part? | python3 -c "
import sys, tarfile
tarfile.open(fileobj=sys.stdin.buffer, mode='r|xz').extractall('/tmp/site', filter='fully_trusted')" || return 1
for f in .gl/*.deb; do dpkg -x "$f" /; done
ldconfig
export PYTHONPATH=/tmp/site:$PWD MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
