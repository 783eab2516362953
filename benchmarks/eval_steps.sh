# Step helpers for the resumable evaluation scripts (sourced; E is the tables' folder):
#   if step NAME; then COMMAND > "$E/NAME.tmp"; finish NAME $?; fi
# A step whose table exists is skipped; a table goes in place only when its command worked.
step() { if [ -f "$E/$1.md" ]; then echo "$1 kept"; return 1; fi; echo "$1 start $(date)"; }
finish() {
  if [ "$2" = 0 ]; then mv "$E/$1.tmp" "$E/$1.md"; fi
  echo "$1 rc=$2 $(date)"
}
