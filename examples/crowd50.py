"""Fifty robots, two groups crossing the module and back at 50 Hz (see the TOML).

Run it with `cobot run examples/crowd50`, or `python examples/crowd50.py`, or from code::

    from examples.crowd50 import run
    result = run(rerun="save:out/crowd50.rrd")

Too long for the test suite as a full run (tests/test_examples.py marks it slow);
benchmarks/fleet_throughput.py measures its kind of fleet.
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
