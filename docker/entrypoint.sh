#!/bin/sh
# The image's entry point: `coexist` itself, after reading secrets. For every COEXIST_X_FILE
# variable (a compose or Kubernetes secret mounted as a file), COEXIST_X is set to the file's
# content, so a password never has to sit in the environment of the compose file or the image.
#   coexist-entrypoint serve ...        -> coexist serve ...
#   coexist-entrypoint -- ray start ... -> ray start ... (Ray's processes run coexist's training
#                                          tasks, which open the store too)
set -eu
for pair in $(env | grep -E '^COEXIST_[A-Z0-9_]+_FILE=' | cut -d= -f1); do
  name=${pair%_FILE}
  file=$(printenv "$pair")
  if [ ! -r "$file" ]; then
    echo "error: $pair names $file, which cannot be read" >&2
    exit 2
  fi
  value=$(cat "$file")
  export "$name=$value"
  unset "$pair"
done
if [ "${1:-}" = "--" ]; then
  shift
  exec "$@"
fi
exec coexist "$@"
