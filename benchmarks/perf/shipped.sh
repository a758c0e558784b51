# Sourced by the GPU scripts (tasks_gpu.sh, vision_gpu.sh): which export a sweep runs.
#
#   run_dir WORK NAME SHIPPED   prints WORK/NAME if a policy of that name was trained there,
#                               else SHIPPED if it exists (the export in results/policies/,
#                               run in place so that the records' `checkpoint` column names
#                               the shipped path, not a folder of the device), else WORK/NAME
#                               (for the caller to train into).
run_dir() {
  if [ ! -d "$1/$2" ] && [ -n "$3" ] && [ -d "$3" ]; then echo "$3"; else echo "$1/$2"; fi
}
