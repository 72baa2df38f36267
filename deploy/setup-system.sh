#!/usr/bin/env bash
# System packages the test suite needs, from Debian's archive. Idempotent: a
# package already installed is not fetched again. Skipped where apt is absent.
set -euo pipefail
need=()
for pkg in ${PIEZOWATCH_DEBIAN_PACKAGES:-prometheus-alertmanager chromium}; do
  # "install ok installed" only: dpkg -s also succeeds for a removed package whose
  # config files remain (Status: deinstall ok config-files), binary gone
  [[ "$(dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null)" == "install ok installed" ]] || need+=("$pkg")
done
if ((${#need[@]})) && command -v apt-get >/dev/null; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${need[@]}"
fi
