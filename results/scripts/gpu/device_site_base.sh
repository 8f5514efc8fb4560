# Sourced on the GPU machine in the first of the two set-up calls (results/scripts/gpu/pack_site.sh), carry
# [".wx1", ".gl"]: keeps the first part for call 2 (device_site.sh), unpacks from it the site without warp (what
# the dm-control backend needs: the wheels of .whl/) into /tmp/site, the GL libraries into /, and sets the
# environment. The dm-control backend runs after this; the mjx backend needs call 2.
mkdir -p /tmp/wx && cp .wx1/* /tmp/wx/ && python3 results/scripts/gpu/site_parts.py base /tmp/wx/part0 /tmp/site || return 1
for f in .gl/*.deb; do dpkg -x "$f" /; done
ldconfig
export PYTHONPATH=/tmp/site:$PWD MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
