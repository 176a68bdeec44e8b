#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the default test suite. Extra arguments go to pytest,
# e.g. `bash scripts/test.sh -m slow` for the long tests, `-m ray` for the Ray ones.
#
# Under CI=true the set-up also installs the `ray` extra (added to any HEADRECON_EXTRAS
# given), so the distributed path is tested on every CI run: there a test whose
# prerequisite is missing fails instead of skipping (tests/conftest.py).
set -euo pipefail
cd "$(dirname "$0")/.."
case "${CI:-}" in
    1 | true | TRUE | True | yes)
        case ",${HEADRECON_EXTRAS:-}," in
            *,ray,*) ;;
            ,,) export HEADRECON_EXTRAS=ray ;;
            *) export HEADRECON_EXTRAS="${HEADRECON_EXTRAS},ray" ;;
        esac
        ;;
esac
bash scripts/setup.sh
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
exec .venv/bin/python -m pytest "$@"
