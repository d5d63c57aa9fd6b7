# Two commands do everything on a fresh machine:  make test   and   make demo.
# They create .venv with the pinned packages, colcon-build the package into install/, and run in the
# environment of scripts/with_env.sh. A second run reuses both: the venv is re-installed only when the
# requirement files change, colcon runs again only when the package's files change.

PYTHON ?= python3
VENV := .venv
ENV := scripts/with_env.sh
.DEFAULT_GOAL := test

# ROS 2 Jazzy already sourced (and importable)? Then the venv sits on top of it instead of the wheels,
# and gets its own copy of every other pin (so that colcon, run from the venv, builds with its python).
ROS_SOURCE := $(shell [ "$$ROS_DISTRO" = jazzy ] && $(PYTHON) -c 'import rclpy' >/dev/null 2>&1 \
                && echo system || echo wheels)
ifeq ($(ROS_SOURCE),system)
  VENV_FLAGS := --system-site-packages
  PIP_FLAGS := --ignore-installed -r requirements-dev.txt
else
  VENV_FLAGS :=
  PIP_FLAGS := -r requirements-ros.txt -r requirements-dev.txt
endif

REQ_FILES := requirements.txt requirements-dev.txt requirements-ros.txt constraints.txt
SRC_FILES := package.xml setup.py setup.cfg resource/cbc_ros \
             $(shell find cbc_ros config meshes -type f ! -name '*.pyc' | LC_ALL=C sort)
VENV_KEY := $(ROS_SOURCE) $(shell command -v $(PYTHON)) $(VENV_FLAGS)
VENV_STAMP := $(VENV)/cbc_ros-requirements-$(shell (echo $(PIP_FLAGS); cat $(REQ_FILES)) | sha1sum | cut -c1-12)
# Names and contents of the package's files: adding, removing or editing one rebuilds.
BUILD_STAMP := install/cbc_ros-build-$(shell (echo $(SRC_FILES); cat $(SRC_FILES)) | sha1sum | cut -c1-12)

.PHONY: test demo setup clean constraints

test: $(BUILD_STAMP)
	$(ENV) python -m pytest -q test

demo: $(BUILD_STAMP)
	$(ENV) python -m cbc_ros.demo

setup: $(BUILD_STAMP)

$(VENV_STAMP): $(REQ_FILES)
	@if [ "$$(cat $(VENV)/cbc_ros-venv-key 2>/dev/null)" != "$(VENV_KEY)" ]; then \
	    echo "creating $(VENV) ($(ROS_SOURCE) ROS 2, $(PYTHON))"; \
	    rm -rf $(VENV) build install log && \
	    $(PYTHON) -m venv $(VENV_FLAGS) $(VENV) && \
	    echo "$(VENV_KEY)" > $(VENV)/cbc_ros-venv-key && \
	    echo "$(ROS_SOURCE)" > $(VENV)/cbc_ros-ros-source; \
	fi
	$(VENV)/bin/python -m pip install -q -c constraints.txt $(PIP_FLAGS)
	rm -f $(VENV)/cbc_ros-requirements-*
	touch $@

$(BUILD_STAMP): $(VENV_STAMP)
	rm -f install/cbc_ros-build-*
	$(ENV) colcon build --base-paths . --build-base build --install-base install
	@test -f install/cbc_ros/share/ament_index/resource_index/packages/cbc_ros || \
	    { echo "colcon did not build cbc_ros as ament_python (no ament index marker)" >&2; exit 1; }
	touch $@

# Re-pin every transitive dependency after a change to the requirement files. The ROS wheels also
# register their ROS packages (rclpy, std_msgs, ...) as distributions; those are left out.
LOCK := build/lock-venv
constraints:
	rm -rf $(LOCK) && $(PYTHON) -m venv $(LOCK)
	$(LOCK)/bin/python -m pip install -q -r requirements-ros.txt -r requirements-dev.txt
	ls $(LOCK)/share/ament_index/resource_index/packages > $(LOCK)/ros-packages
	{ echo "# Every package that 'make test' installs, pinned. Made by 'make constraints'."; \
	  $(LOCK)/bin/python -m pip freeze --all --exclude pip | LC_ALL=C sort -f \
	  | awk -F== 'NR == FNR { ros[$$0] = 1; next } !($$1 in ros)' $(LOCK)/ros-packages -; } > constraints.txt
	rm -rf $(LOCK)

clean:
	rm -rf $(VENV) build install log
