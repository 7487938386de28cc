"""The long reliability run (``make reliability``): the suite's fault tests at production scale,
against real ``gmflow serve`` subprocesses, with a committed report of the figures."""
