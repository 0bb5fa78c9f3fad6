#!/usr/bin/env bash
# Rebuild src/closecap/viz/assets/viewer.bundle.js from src/closecap/viz/web/viewer.js.
# Needs Node.js and npm (registry access); pins three.js 0.170.0 (MIT) and esbuild 0.24.0.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
work="${VIEWER_BUILD_DIR:-$(mktemp -d)}"
cd "$work"
[ -f package.json ] || npm init -y -q >/dev/null
npm install -q --no-audit --no-fund three@0.170.0 esbuild@0.24.0
cp "$root/src/closecap/viz/web/viewer.js" ./viewer.js
./node_modules/.bin/esbuild viewer.js --bundle --minify --format=iife --target=es2019 \
  --legal-comments=inline --outfile="$root/src/closecap/viz/assets/viewer.bundle.js"
cp node_modules/three/LICENSE "$root/src/closecap/viz/assets/LICENSE.three.txt"
echo "wrote $root/src/closecap/viz/assets/viewer.bundle.js"
