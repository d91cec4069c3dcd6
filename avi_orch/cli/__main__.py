from avi_orch.cli import entry

entry()
