# Two commands for a fresh machine (each creates .venv with Python 3.12 if missing):
#   make run    set up, then run the main job: python agents/plan_pusht.py on the shipped checkpoint
#   make test   set up, then run the test suite (what CI runs)
export HF_HUB_OFFLINE := 1
export SDL_AUDIODRIVER := dummy
export SDL_VIDEODRIVER := dummy
ARGS ?=
# pytest-xdist workers: one per core this process may use (nproc, not the host's count), at most 8
TEST_WORKERS ?= $(shell n=$$(nproc 2>/dev/null || echo 1); [ $$n -gt 8 ] && n=8; echo $$n)

.PHONY: venv run test
venv:
	@bash scripts/venv.sh

run: venv
	.venv/bin/python agents/plan_pusht.py $(ARGS)

# pytest exits 5 when it collects no test: that is a failure of the suite, not a pass. --dist loadgroup keeps
# the tests of one expensive session fixture (xdist_group, tests/conftest.py) on one worker.
test: venv
	.venv/bin/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup $(ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests" >&2; exit 1; fi; exit $$rc
