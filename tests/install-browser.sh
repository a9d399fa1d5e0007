#!/bin/sh
# Debian's chromium for the viewer's browser tests (Playwright drives /usr/bin/chromium; it cannot
# download its own browser here). Needs root; without it the browser tests skip (fail under CI=true).
command -v chromium >/dev/null 2>&1 && exit 0
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
else
  echo "install-browser: chromium missing and not root; the browser tests will be skipped" >&2
fi
exit 0
