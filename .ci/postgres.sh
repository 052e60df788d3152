#!/usr/bin/env bash
# A throwaway PostgreSQL server for the store tests, on 127.0.0.1 only.
#
#   eval "$(bash .ci/postgres.sh start)"     # exports TASKKB_TEST_PG_URL, TASKKB_TEST_PG_DIR
#   ...run the tests...
#   bash .ci/postgres.sh stop "$TASKKB_TEST_PG_DIR"
#
# start [--no-install]
#   Finds the server binaries (PG_BINDIR, else the newest /usr/lib/postgresql/*/bin, else
#   initdb/pg_ctl on PATH); when there are none, installs Debian's `postgresql` with apt-get
#   (not with --no-install). Creates a cluster in a new temporary directory (password auth,
#   random password, no fsync: the data is thrown away), starts it on a free port of
#   127.0.0.1 with its socket in that directory, creates the database `taskkb`, and prints
#   the two `export` lines on stdout. Everything else goes to stderr. As root, the server runs
#   as the `postgres` user (or a `taskkb-pg` system user made for it): PostgreSQL refuses root.
#   Exit status 3: no binaries and --no-install.
# stop DIR
#   Stops the server started in DIR and deletes DIR (only a directory this script made).
# Sourced (`source .ci/postgres.sh`): starts a server, exports the two variables into the
#   sourcing shell, and sets that shell's EXIT trap to stop it.

if [[ "${BASH_SOURCE[0]}" != "$0" ]]; then
    _taskkb_pg_script="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/postgres.sh"
    _taskkb_pg_env="$(bash "$_taskkb_pg_script" start)" || return 1
    eval "$_taskkb_pg_env"
    # shellcheck disable=SC2064  # expand the script's path now
    trap "bash '$_taskkb_pg_script' stop \"\$TASKKB_TEST_PG_DIR\" || true" EXIT
    unset _taskkb_pg_env _taskkb_pg_script
    return 0
fi

set -euo pipefail

MARKER=".taskkb-throwaway-postgres"

log() { echo "postgres.sh: $*" >&2; }
die() { log "$*"; exit 1; }

find_bindir() {
    local d
    if [[ -n "${PG_BINDIR:-}" && -x "$PG_BINDIR/initdb" && -x "$PG_BINDIR/pg_ctl" ]]; then
        echo "$PG_BINDIR"; return 0
    fi
    for d in $(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V -r); do
        if [[ -x "$d/initdb" && -x "$d/pg_ctl" && -x "$d/postgres" ]]; then
            echo "$d"; return 0
        fi
    done
    if command -v initdb >/dev/null 2>&1 && command -v pg_ctl >/dev/null 2>&1; then
        dirname "$(readlink -f "$(command -v initdb)")"; return 0
    fi
    return 1
}

install_postgres() {
    log "no PostgreSQL server binaries found: installing Debian's postgresql"
    local sudo=()
    if [[ $EUID -ne 0 ]]; then
        command -v sudo >/dev/null 2>&1 || die "not root and no sudo: install postgresql first"
        sudo=(sudo)
    fi
    "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get update -q >&2
    "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql >&2
}

free_port() {
    python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

# as_owner USER CMD...: run CMD as USER (root only), or as ourselves.
as_owner() {
    local owner="$1"; shift
    if [[ $EUID -ne 0 ]]; then
        "$@"
    elif command -v runuser >/dev/null 2>&1; then
        runuser -u "$owner" -- "$@"
    else
        setpriv --reuid="$owner" --regid="$(id -g "$owner")" --init-groups -- "$@"
    fi
}

server_user() {
    if [[ $EUID -ne 0 ]]; then id -un; return; fi
    if id postgres >/dev/null 2>&1; then echo postgres; return; fi
    if ! id taskkb-pg >/dev/null 2>&1; then
        useradd --system --no-create-home --shell /usr/sbin/nologin taskkb-pg >&2
    fi
    echo taskkb-pg
}

_PG_DIR=""
cleanup_failed_start() {
    if [[ -n "$_PG_DIR" ]]; then
        log "start failed: removing $_PG_DIR"
        stop "$_PG_DIR" >/dev/null 2>&1 || true
    fi
}

start() {
    local install=1
    [[ "${1:-}" == "--no-install" ]] && install=0
    local bindir
    if ! bindir="$(find_bindir)"; then
        if [[ $install -eq 0 ]]; then
            log "no PostgreSQL server binaries (initdb, pg_ctl) found"
            exit 3
        fi
        install_postgres
        bindir="$(find_bindir)" || die "postgresql installed but initdb/pg_ctl not found"
    fi
    local owner dir password port
    owner="$(server_user)"
    dir="$(mktemp -d "${TMPDIR:-/tmp}/taskkb-pg.XXXXXX")"
    touch "$dir/$MARKER"
    password="$(python3 -c 'import secrets; print(secrets.token_hex(16))')"
    printf '%s\n' "$password" > "$dir/pwfile"
    chmod 700 "$dir"
    chmod 600 "$dir/pwfile"
    [[ $EUID -eq 0 ]] && chown -R "$owner" "$dir"
    _PG_DIR="$dir"
    trap cleanup_failed_start EXIT

    as_owner "$owner" "$bindir/initdb" -D "$dir/data" -U postgres --pwfile="$dir/pwfile" \
        -A scram-sha-256 -E UTF8 --locale=C --no-sync >"$dir/initdb.log" 2>&1 \
        || { cat "$dir/initdb.log" >&2; die "initdb failed"; }
    rm -f "$dir/pwfile"

    local tries=0
    while :; do
        port="$(free_port)"
        if as_owner "$owner" "$bindir/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 60 \
            -o "-c listen_addresses=127.0.0.1 -p $port -k $dir -c fsync=off \
                -c synchronous_commit=off -c full_page_writes=off -c max_connections=200" \
            start >&2; then
            break
        fi
        tries=$((tries + 1))
        [[ $tries -lt 3 ]] || { cat "$dir/server.log" >&2; die "the server did not start"; }
    done
    echo "$port" > "$dir/port"
    [[ $EUID -eq 0 ]] && chown "$owner" "$dir/port"

    PGPASSWORD="$password" "$bindir/createdb" -h 127.0.0.1 -p "$port" -U postgres taskkb \
        || die "createdb failed"
    _PG_DIR=""
    log "$("$bindir/postgres" --version) on 127.0.0.1:$port, data in $dir"
    echo "export TASKKB_TEST_PG_URL=postgresql+psycopg://postgres:$password@127.0.0.1:$port/taskkb"
    echo "export TASKKB_TEST_PG_DIR=$dir"
}

stop() {
    local dir="${1:-}"
    [[ -n "$dir" && -f "$dir/$MARKER" ]] || die "stop: $dir is not a directory made by this script"
    local bindir owner
    if [[ -f "$dir/data/postmaster.pid" ]] && bindir="$(find_bindir)"; then
        owner="$(stat -c %U "$dir/data")"
        as_owner "$owner" "$bindir/pg_ctl" -D "$dir/data" -m immediate -w stop >&2 || true
    fi
    rm -rf -- "$dir"
}

case "${1:-}" in
    start) shift; start "$@" ;;
    stop) shift; stop "$@" ;;
    *) die "usage: $0 start [--no-install] | stop DIR" ;;
esac
