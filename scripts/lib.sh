# Shell helpers shared by scripts/dist.sh and scripts/wheel.sh (sourced, not run).

# copy_bundle SRC DST: a bundle's model.json, the files it lists and its model card
# (README.md); not the pictures beside them.
copy_bundle() {
  mkdir -p "$2"
  local f
  for f in model.json README.md $(python3 -c 'import json, sys; print(" ".join(json.load(open(sys.argv[1]))["files"]))' "$1/model.json"); do
    if [ -f "$1/$f" ]; then cp "$1/$f" "$2/"; fi
  done
}
