"""The first part of the mjx site tarball (results/scripts/gpu/pack_site.sh) on its own.

pack_site.sh writes every non-warp file before warp's, so the first part (.wx1/part0, cut from the xz stream) holds
the whole dm-control site even though it ends in the middle of warp. This reads that part as a stream and stops at
the first warp member, so the cut is never reached.

  python3 results/scripts/gpu/site_parts.py check PART        exit 0 if PART holds every non-warp member whole
  python3 results/scripts/gpu/site_parts.py base PART DEST    the same, extracting those members into DEST
"""

import sys
import tarfile


def read_base(part: str, dest: str | None) -> int:
    n = 0
    try:
        with open(part, "rb") as f, tarfile.open(fileobj=f, mode="r|xz") as tar:
            for member in tar:
                if member.name.startswith("warp"):
                    print(f"{n} members before warp's (the dm-control site) from {part}")
                    return 0
                if dest is not None:
                    tar.extract(member, dest, filter="fully_trusted")
                n += 1
    except (EOFError, tarfile.ReadError) as e:
        if n == 0:
            print(f"{part} does not start an xz tar stream ({e}): give the first part, .wx1/part0", file=sys.stderr)
            return 1
        print(f"{part} ends after {n} members, before warp's ({e}): the dm-control site is incomplete; "
              "repack with a larger first part (results/scripts/gpu/pack_site.sh)", file=sys.stderr)
        return 1
    print(f"{part} holds no warp member: not the first part of pack_site.sh's tarball", file=sys.stderr)
    return 1


if __name__ == "__main__":
    if len(sys.argv) < 3 or sys.argv[1] not in ("check", "base") or (sys.argv[1] == "base") != (len(sys.argv) == 4):
        sys.exit(__doc__)
    sys.exit(read_base(sys.argv[2], sys.argv[3] if sys.argv[1] == "base" else None))
