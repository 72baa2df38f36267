#!/usr/bin/env bash
# The Debian packages the integration tests need (`make test`; `make demo` needs none of
# them): Chromium for the browser tests, Prometheus Alertmanager for the push tests, Prometheus
# (promtool) for the shipped scrape config and rules.
# Idempotent: a package already installed is not fetched again. Run as root (or with
# sudo); run by another user with packages missing, it says what to run and stops.
set -euo pipefail
packages=${PIEZOWATCH_DEBIAN_PACKAGES:-prometheus-alertmanager prometheus chromium}
need=()
for pkg in $packages; do
  # "install ok installed" only: dpkg -s also succeeds for a removed package whose
  # config files remain (Status: deinstall ok config-files), binary gone
  [[ "$(dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null)" == "install ok installed" ]] || need+=("$pkg")
done
((${#need[@]})) || exit 0
if ! command -v apt-get >/dev/null; then
  echo "piezowatch: no apt-get here: install ${need[*]} by hand, or the tests that need them are skipped" >&2
  exit 0
fi
if [[ $(id -u) -ne 0 ]]; then
  echo "piezowatch: the integration tests need the Debian packages ${need[*]}; install them with: sudo apt-get install -y --no-install-recommends ${need[*]}" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${need[@]}"
