#!/usr/bin/env bash
# Headless Chromium and its WebDriver for the browser tests (tests/test_browser.py).
#
#   eval "$(bash .ci/chromium.sh)"     # exports TASKKB_CHROMIUM, TASKKB_CHROMEDRIVER
#   source .ci/chromium.sh             # the same, into the sourcing shell
#
# Finds Debian's `chromium` and `chromium-driver` binaries (TASKKB_CHROMIUM and
# TASKKB_CHROMEDRIVER when already set and executable, else chromium / chromedriver on PATH,
# else /usr/lib/chromium/); when either is missing, installs both packages with apt-get (as
# root, or through sudo when it is there). Running it again installs nothing. Checks that the
# browser starts headless, then prints the two `export` lines on stdout; everything else goes
# to stderr. Also exports SE_OFFLINE=true so that Selenium never tries to download a driver.
# Exit status 3 (return 3 when sourced): Chromium could not be installed or does not start;
# the browser tests then skip, naming the reason.

_taskkb_chromium_main() {
    local log_prefix="chromium.sh:"
    local browser="" driver="" c
    _find() {
        browser="" driver=""
        for c in "${TASKKB_CHROMIUM:-}" "$(command -v chromium 2>/dev/null)" /usr/bin/chromium \
            /usr/lib/chromium/chromium; do
            if [[ -n "$c" && -x "$c" ]]; then browser="$c"; break; fi
        done
        for c in "${TASKKB_CHROMEDRIVER:-}" "$(command -v chromedriver 2>/dev/null)" \
            /usr/bin/chromedriver /usr/lib/chromium/chromedriver; do
            if [[ -n "$c" && -x "$c" ]]; then driver="$c"; break; fi
        done
        [[ -n "$browser" && -n "$driver" ]]
    }
    if ! _find; then
        echo "$log_prefix chromium or chromedriver missing: installing Debian's chromium and chromium-driver" >&2
        local sudo=()
        if [[ $EUID -ne 0 ]]; then
            if ! command -v sudo >/dev/null 2>&1; then
                echo "$log_prefix not root and no sudo: install chromium and chromium-driver first" >&2
                return 3
            fi
            sudo=(sudo)
        fi
        if ! "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get update -q >&2 \
            || ! "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -q \
                --no-install-recommends chromium chromium-driver >&2; then
            echo "$log_prefix apt-get could not install chromium chromium-driver" >&2
            return 3
        fi
        if ! _find; then
            echo "$log_prefix installed, but no chromium/chromedriver binary found" >&2
            return 3
        fi
    fi
    # The check: a headless start that prints the DOM of an empty page.
    local out
    if ! out="$(timeout 60 "$browser" --headless --no-sandbox --disable-gpu \
        --disable-dev-shm-usage --dump-dom about:blank 2>/dev/null)" \
        || [[ "$out" != *"<body>"* ]]; then
        echo "$log_prefix $browser does not start headless" >&2
        return 3
    fi
    echo "$log_prefix $("$browser" --version 2>/dev/null) at $browser; driver $driver" >&2
    echo "export TASKKB_CHROMIUM=$browser"
    echo "export TASKKB_CHROMEDRIVER=$driver"
    echo "export SE_OFFLINE=true"
}

if [[ "${BASH_SOURCE[0]}" != "$0" ]]; then
    # Sourced: export into the caller's shell; a failure leaves the tests to skip.
    if _taskkb_chromium_env="$(_taskkb_chromium_main)"; then
        eval "$_taskkb_chromium_env"
        unset _taskkb_chromium_env
    else
        unset _taskkb_chromium_env
        return 3
    fi
else
    set -uo pipefail
    _taskkb_chromium_main
fi
