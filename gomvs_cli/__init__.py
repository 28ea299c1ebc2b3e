"""The thin click CLI: parse options, build the stage config, call ``pipelines.<stage>.run``."""
