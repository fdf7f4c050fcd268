"""A long day: the busy day's fleet served by a seeded two-hour task stream (see the TOML).

Run it with `cobot run examples/long_day`, or `python examples/long_day.py`, or
from code::

    from examples.long_day import run
    result = run()
    print("\n".join(result.fleet.lines()))
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
