#!/usr/bin/env bash
# Run a command in the project's environment:   scripts/with_env.sh CMD [ARGS...]
# or load that environment into a shell:        source scripts/with_env.sh
#
# The environment: the project venv (.venv) first on PATH; AMENT_PREFIX_PATH with the venv's ament
# index (the ROS wheels install one there); the colcon install space (install/setup.bash); DDS kept on
# loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) in a ROS_DOMAIN_ID of this run's own (1..100,
# from the process id; set CBC_ROS_DOMAIN_ID to choose it). Where the venv was made on top of a
# sourced ROS 2 Jazzy install, that install must be sourced here too. `make setup` creates it all.

cbc_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)

cbc_env_fail() {
    echo "with_env.sh: $*" >&2
    return 1
}

cbc_load_env() {
    local venv="$cbc_root/.venv"
    [ -x "$venv/bin/python" ] || { cbc_env_fail "no venv at $venv; run 'make setup' first"; return; }
    if [ "$(cat "$venv/cbc_ros-ros-source" 2>/dev/null)" = system ] && [ "${ROS_DISTRO:-}" != jazzy ]; then
        cbc_env_fail "$venv was made on a sourced ROS 2 Jazzy; source /opt/ros/jazzy/setup.bash first"
        return
    fi
    export VIRTUAL_ENV="$venv"
    case ":$PATH:" in *":$venv/bin:"*) ;; *) export PATH="$venv/bin:$PATH" ;; esac
    if [ -d "$venv/share/ament_index" ]; then
        case ":${AMENT_PREFIX_PATH:-}:" in
            *":$venv:"*) ;;
            *) export AMENT_PREFIX_PATH="$venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
        esac
    fi
    if [ -f "$cbc_root/install/setup.bash" ]; then
        # colcon's scripts are not written for `set -u`.
        local had_u=0
        case $- in *u*) had_u=1; set +u ;; esac
        # shellcheck disable=SC1091
        . "$cbc_root/install/setup.bash"
        if [ "$had_u" = 1 ]; then set -u; fi
    fi
    export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
    export CBC_ROS_DOMAIN_ID="${CBC_ROS_DOMAIN_ID:-$(( $$ % 100 + 1 ))}"
    case $CBC_ROS_DOMAIN_ID in
        ''|*[!0-9]*) cbc_env_fail "CBC_ROS_DOMAIN_ID='$CBC_ROS_DOMAIN_ID' is not an integer 0..232"; return ;;
    esac
    [ "$CBC_ROS_DOMAIN_ID" -le 232 ] || { cbc_env_fail "CBC_ROS_DOMAIN_ID=$CBC_ROS_DOMAIN_ID is above 232"; return; }
    export ROS_DOMAIN_ID="$CBC_ROS_DOMAIN_ID"
}

if [ "${BASH_SOURCE[0]}" != "$0" ]; then
    cbc_load_env
    return
fi
[ $# -gt 0 ] || { cbc_env_fail "usage: scripts/with_env.sh CMD [ARGS...]  (or: source scripts/with_env.sh)"; exit 2; }
cbc_load_env || exit 1
exec "$@"
