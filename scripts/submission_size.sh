#!/usr/bin/env bash
# Size of what a submission sends, to check before a session stops: the limits are 512 MiB
# packed and 256 MiB of diffs (every commit's diff added up as text, binary files included:
# a replaced 48 MB checkpoint counts its old and new bytes, ~97 MB). Usage:
#   bash scripts/submission_size.sh BASE_COMMIT   (the last commit that already landed)
set -euo pipefail
cd "$(dirname "$0")/.."
base="${1:?pass the last landed commit}"
diff_bytes=$(git log -p --text --format= "$base"..HEAD | wc -c)
pack_bytes=$(git rev-list --objects "$base"..HEAD | git pack-objects --stdout -q | wc -c)
python3 -c "import sys; d, p = map(int, sys.argv[1:]); print(f'diffs: {d / 2**20:.1f} MiB of 256 MiB'); print(f'packed: {p / 2**20:.1f} MiB of 512 MiB')" "$diff_bytes" "$pack_bytes"
