#!/usr/bin/env bash
# Installs Blender (Debian's `blender` package, headless use only) for `generate --renderer cycles`
# and its tests, unless a Blender already runs ($DETR_POSE_BLENDER, else `blender` on the PATH).
# Idempotent; needs root (or sudo) only when it installs. About a minute on a fresh machine.
set -euo pipefail
blender="${DETR_POSE_BLENDER:-blender}"
if "$blender" --version >/dev/null 2>&1; then
  exit 0
fi
sudo=""
if [ "$(id -u)" != 0 ]; then
  sudo="sudo"
fi
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get update -qq
$sudo apt-get install -y -qq --no-install-recommends blender >/dev/null
blender --version | head -n 1
