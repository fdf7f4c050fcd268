"""A busy day: 5 robots, 2 docks, 20 mixed fleet tasks, robots charging on their own (see the TOML).

Run it with `cobot run examples/busy_day`, or `python examples/busy_day.py`, or
from code::

    from examples.busy_day import run
    result = run()
    print("\n".join(result.fleet.lines()))
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
