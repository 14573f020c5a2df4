#!/usr/bin/env bash
# A bounded libFuzzer run of the C parser and codec (firmware/fuzz_parser.c) with ASan and UBSan.
#   firmware/run_fuzzer.sh [SECONDS]     (default 30)
# Seeds the corpus with the test vectors' frames. Exits 0 with a message, running nothing, when
# clang with -fsanitize=fuzzer is not installed (Debian: apt-get install -y clang); a crash, a
# leak or a failed check of the harness exits non-zero and leaves the reproducer (crash-*) in the current directory.
set -euo pipefail
seconds="${1:-30}"
out="$(pwd)"
here="$(cd "$(dirname "$0")" && pwd)"
if ! command -v clang >/dev/null 2>&1; then
    echo "libFuzzer skipped: clang not found (apt-get install -y clang)"
    exit 0
fi
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
if ! clang -std=c99 -g -O1 -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all \
        -o "$work/fuzz_parser" "$here/fuzz_parser.c" "$here/softnav_proto.c" 2>"$work/build.log"; then
    echo "libFuzzer skipped: clang cannot build with -fsanitize=fuzzer here: $(head -c 300 "$work/build.log")"
    exit 0
fi
mkdir "$work/corpus"
# each test vector's frame (firmware/test_vectors.txt: name, hex), behind the harness's two
# control bytes (payload bound 255, chunk size 7)
i=0
while read -r _ hex; do
    printf '\377\007' >"$work/corpus/v$i"
    printf '%s' "$hex" | xxd -r -p >>"$work/corpus/v$i"
    i=$((i + 1))
done <"$here/test_vectors.txt"
# No RSS limit (-rss_limit_mb=0), a 2048 MB limit on any single allocation instead: libFuzzer
# reads its RSS as getrusage's ru_maxrss, which Linux carries across fork and exec, so started
# from a big process (a pytest worker after the ROM tests, 2533 MB) it stopped at once on
# "out-of-memory" with 24 MB live. The codec and the driver allocate nothing (static buffers).
"$work/fuzz_parser" -max_total_time="$seconds" -max_len=4096 -rss_limit_mb=0 -malloc_limit_mb=2048 \
    -artifact_prefix="$out/" "$work/corpus" 2>&1 | tail -n 8
echo "libFuzzer: ${seconds} s of firmware/fuzz_parser.c, no failure"
