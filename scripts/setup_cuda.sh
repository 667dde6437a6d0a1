#!/usr/bin/env bash
# Builds detr-pose with the CubeCL CUDA backend (`--features cuda`, `--device cuda[:N]`) without internet
# beyond the package registries. EXPERIMENTAL: built and started here, never yet run on a GPU.
#
# cubecl-cuda 0.11 always builds cubecl-llvm, whose tracel-llvm-bundler build script downloads LLVM 23.1
# from GitHub; that download is not reachable here, and no cargo feature avoids it. The bundler skips it
# when `$XDG_DATA_HOME/tracel/tracel-llvm-23.1.0-4/.tracel-llvm-installed` exists and then links against
# that folder's `bin/llvm-config --link-static`. This script fills that folder from Debian's LLVM 23
# packages (deb.debian.org, sid: llvm-23, llvm-23-dev, libllvm23, libpolly-23-dev), unpacked with
# `dpkg -x` (nothing is installed system-wide), and puts `libzstd.so` / `liblibz3.so` links where the
# linker finds them (LLVM's static link line names `-lzstd` and, from Debian's build, `-llibz3`).
# No CUDA toolkit is needed to build: cudarc opens libcuda and NVRTC at run time.
#
#   bash scripts/setup_cuda.sh            # -> target-cuda/release/detr-pose
#   target-cuda/release/detr-pose predict --device cuda IMAGE ...
set -euo pipefail
cd "$(dirname "$0")/.."
root="$PWD"
version=23.1.0-4
data="${XDG_DATA_HOME:-$HOME/.local/share}"
prefix="$data/tracel/tracel-llvm-$version"
mirror="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
debs="$root/.cache/llvm-23-debs"

if [[ ! -f "$prefix/.tracel-llvm-installed" ]]; then
  mkdir -p "$debs" "$debs/root"
  index="$debs/Packages"
  if [[ ! -f "$index" ]]; then
    curl -fsSL "$mirror/dists/sid/main/binary-amd64/Packages.xz" | xz -dc > "$index.tmp"
    mv "$index.tmp" "$index"
  fi
  for package in llvm-23 llvm-23-dev libllvm23 libpolly-23-dev llvm-23-tools llvm-23-runtime llvm-23-linker-tools libclang-cpp23; do
    file=$(awk -v p="$package" '$1=="Package:"{hit=($2==p)} hit && $1=="Filename:"{print $2; exit}' "$index")
    [[ -n "$file" ]] || { echo "error: $package is not in $mirror sid" >&2; exit 1; }
    deb="$debs/$(basename "$file")"
    if [[ ! -f "$deb" ]]; then
      curl -fsSL -o "$deb.tmp" "$mirror/$file"
      mv "$deb.tmp" "$deb"
    fi
    dpkg -x "$deb" "$debs/root"
  done
  mkdir -p "$(dirname "$prefix")"
  rm -rf "$prefix"
  # Debian's usr/lib/llvm-23 points into usr/include and usr/lib/x86_64-linux-gnu with relative links:
  # copy with the links followed, so the prefix stands alone.
  # (build/ holds cyclic links and is not needed.)
  mkdir -p "$prefix"
  for part in bin include lib share cmake; do
    [[ -e "$debs/root/usr/lib/llvm-23/$part" ]] && cp -rL "$debs/root/usr/lib/llvm-23/$part" "$prefix/"
  done
  "$prefix/bin/llvm-config" --version >/dev/null
  touch "$prefix/.tracel-llvm-installed"
fi
echo "LLVM for cubecl: $prefix ($("$prefix/bin/llvm-config" --version))"

links="$root/.cache/llvm-links"
mkdir -p "$links"
zstd=$(ls /usr/lib/x86_64-linux-gnu/libzstd.so* 2>/dev/null | head -n 1)
z3=$(ls /usr/lib/x86_64-linux-gnu/libz3.so* 2>/dev/null | head -n 1)
[[ -n "$zstd" && -n "$z3" ]] || { echo "error: libzstd / libz3 shared libraries not found (apt-get install libzstd1 libz3-4)" >&2; exit 1; }
ln -sfn "$zstd" "$links/libzstd.so"
ln -sfn "$z3" "$links/liblibz3.so"
ln -sfn "$z3" "$links/libz3.so"
export LIBRARY_PATH="$links${LIBRARY_PATH:+:$LIBRARY_PATH}"

# Debian sid's static LLVM was built against glibc 2.38, whose C23 headers turn strtol & co. into
# __isoc23_strtol & co. On an older glibc (Debian 12 has 2.36) those symbols do not exist: link a three-line
# shim to the classic functions (they differ only in C23's "0b" prefix, which LLVM does not rely on).
glibc=$(getconf GNU_LIBC_VERSION | awk '{print $2}')
if [[ "$(printf '%s\n' "$glibc" 2.38 | sort -V | head -n 1)" != 2.38 ]]; then
  cat > "$links/isoc23_shim.c" <<'C'
#include <stdlib.h>
long __isoc23_strtol(const char *s, char **end, int base) { return strtol(s, end, base); }
long long __isoc23_strtoll(const char *s, char **end, int base) { return strtoll(s, end, base); }
unsigned long long __isoc23_strtoull(const char *s, char **end, int base) { return strtoull(s, end, base); }
unsigned long __isoc23_strtoul(const char *s, char **end, int base) { return strtoul(s, end, base); }
C
  cc -O2 -fPIC -c "$links/isoc23_shim.c" -o "$links/isoc23_shim.o"
  ar rcs "$links/libisoc23_shim.a" "$links/isoc23_shim.o"
  # LLVM's link line already names -llibz3: make that a linker script pulling in libz3 and the shim, so no
  # RUSTFLAGS change (which would rebuild every crate) is needed.
  rm -f "$links/liblibz3.so"
  echo "INPUT($z3 $links/libisoc23_shim.a)" > "$links/liblibz3.so"
  echo "glibc $glibc < 2.38: -llibz3 also links $links/libisoc23_shim.a (LLVM's __isoc23_* references)"
fi
export XDG_DATA_HOME="$data"
cargo build --release -p detr-pose --features cuda --target-dir target-cuda
echo "built target-cuda/release/detr-pose with the CubeCL CUDA backend (experimental: --device cuda[:N])"
