#!/usr/bin/env bash
# Run rawtool stages over many scene folders; keep going past failures; print a summary.
#
#   pipelines/batch.sh SCENES_DIR [STAGE ...]      (default stages: ingest tonemap)
#
# Each scene is a sub-folder of SCENES_DIR with a raw/ folder. A stage that is already done
# (and not stale) is skipped; a failing scene is reported and the others go on. Logs go to
# SCENE/batch.log. The summary reads `rawtool status SCENE --json`. Exit code: the number
# of failed scenes (0 when all succeeded), capped at 100.
set -u
RAWTOOL=${RAWTOOL:-rawtool}
dir=${1:?usage: batch.sh SCENES_DIR [STAGE ...]}
shift
stages=("$@")
[ ${#stages[@]} -gt 0 ] || stages=(ingest tonemap)
failed=0
for scene in "$dir"/*/; do
  scene=${scene%/}
  [ -d "$scene/raw" ] || continue
  for stage in "${stages[@]}"; do
    state=$("$RAWTOOL" status "$scene" --json | python3 -c "import json,sys; print(json.load(sys.stdin)['stages']['$stage']['state'])")
    [ "$state" = done ] && continue
    if ! "$RAWTOOL" "$stage" "$scene" --quiet >>"$scene/batch.log" 2>&1; then
      echo "FAILED $scene: $stage ($(tail -n 1 "$scene/batch.log"))" >&2
      failed=$((failed + 1))
      break
    fi
  done
done
printf '%-30s' scene; printf ' %-8s' "${stages[@]}"; echo
for scene in "$dir"/*/; do
  [ -d "$scene/raw" ] || continue
  printf '%-30s' "$(basename "$scene")"
  "$RAWTOOL" status "${scene%/}" --json | python3 -c '
import json, sys
st = json.load(sys.stdin)["stages"]
print("".join(" %-8s" % st[s]["state"] for s in sys.argv[1:]))' "${stages[@]}"
done
exit $((failed > 100 ? 100 : failed))
