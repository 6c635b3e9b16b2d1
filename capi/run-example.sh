#!/usr/bin/env bash
# Builds the C API (release), checks that libivmp.so exports every function ivmp.h declares,
# compiles capi/examples/drive.c as strict C99 against the shared library and against the static
# one, and runs both; fails unless each exits 0. Honours CARGO_TARGET_DIR (and any other target
# directory cargo is configured with). Needs a C compiler: installs gcc with apt-get when `cc`
# is missing and this runs as root (CI).
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v cc >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq gcc
  else
    echo "run-example.sh: no C compiler (cc); install gcc" >&2
    exit 1
  fi
fi

cargo build --locked --release -p ivmp-capi
target=$(cargo metadata --no-deps --format-version 1 |
  sed -n 's/.*"target_directory":"\([^"]*\)".*/\1/p')
lib="$target/release"
[ -f "$lib/libivmp.so" ] || { echo "run-example.sh: no $lib/libivmp.so" >&2; exit 1; }

# Every function the header declares is a dynamic symbol of the library.
# (The preprocessor drops the comments.)
declared=$(cc -E -P capi/include/ivmp.h | grep -o '\bivmp_[a-z_]*[[:space:]]*(' | tr -d '( \t' |
  sort -u)
if command -v nm >/dev/null 2>&1; then
  exported=$(nm -D --defined-only "$lib/libivmp.so" | awk '$2 == "T" && $3 ~ /^ivmp_/ {print $3}' |
    sort -u)
  missing=$(comm -23 <(echo "$declared") <(echo "$exported"))
  if [ -n "$missing" ]; then
    echo "run-example.sh: declared in ivmp.h but not exported by libivmp.so:" $missing >&2
    exit 1
  fi
  echo "libivmp.so exports all $(echo "$declared" | wc -l) functions of ivmp.h"
fi

out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
cflags=(-std=c99 -Wall -Wextra -Werror -pedantic -I capi/include)
cc "${cflags[@]}" capi/examples/drive.c -o "$out/drive" -L "$lib" -livmp -lm -ldl -lpthread
cc "${cflags[@]}" capi/examples/drive.c -o "$out/drive-static" "$lib/libivmp.a" -lm -ldl -lpthread

echo "--- drive (shared)"
if ! LD_LIBRARY_PATH="$lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" "$out/drive"; then
  echo "run-example.sh: drive (shared) failed" >&2
  exit 1
fi
echo "--- drive (static)"
if ! "$out/drive-static"; then
  echo "run-example.sh: drive (static) failed" >&2
  exit 1
fi
