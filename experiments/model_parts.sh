#!/usr/bin/env bash
# A model in parts small enough for the device tool to bring back (no file of 16 MiB or more; the lite model is
# 16.8 MB), and back in one piece, checked against the sha256 taken before the split:
#
#   experiments/model_parts.sh split MODEL OUT   # OUT/model.safetensors.part-00, -01, ... and .sha256
#   experiments/model_parts.sh join FROM DEST    # FROM's parts joined into DEST if the sha256 matches, else exit 1
set -euo pipefail
case "${1:-}" in
  split)
    model=${2:?usage: model_parts.sh split MODEL OUT}
    out=${3:?usage: model_parts.sh split MODEL OUT}
    rm -f "$out"/model.safetensors.part-*
    split -b 15M -d "$model" "$out/model.safetensors.part-"
    echo "$(sha256sum < "$model" | cut -d' ' -f1)  model.safetensors" > "$out/model.safetensors.sha256"
    ;;
  join)
    from=${2:?usage: model_parts.sh join FROM DEST}
    dest=${3:?usage: model_parts.sh join FROM DEST}
    parts=("$from"/model.safetensors.part-*)
    if [ ! -f "${parts[0]}" ] || [ ! -f "$from/model.safetensors.sha256" ]; then
      echo "$from: no model.safetensors.part-* and model.safetensors.sha256 (what model_parts.sh split writes)" >&2
      exit 2
    fi
    cat "${parts[@]}" > "$dest.tmp"
    expected=$(cut -d' ' -f1 "$from/model.safetensors.sha256")
    found=$(sha256sum < "$dest.tmp" | cut -d' ' -f1)
    if [ "$expected" != "$found" ]; then
      rm -f "$dest.tmp"
      echo "the joined parts' sha256 is $found, the one taken before the split $expected: a part is missing or" \
        "damaged" >&2
      exit 1
    fi
    mv "$dest.tmp" "$dest"
    echo "joined $dest (sha256 $found)"
    ;;
  *)
    echo "usage: experiments/model_parts.sh split MODEL OUT | join FROM DEST" >&2
    exit 2
    ;;
esac
