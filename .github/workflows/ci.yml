name: ci
on: [push, pull_request]
jobs:
  test:
    runs-on: ubuntu-latest
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      # `make test` makes the venv (torch 2.13.0 CPU first, then simdrive[dev,ray]) and runs the suite,
      # including the navtest-mini score regression against tests/baselines/.
      - run: bash .ci/run
