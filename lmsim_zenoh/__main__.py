from lmsim_zenoh.cli import entry

entry()
