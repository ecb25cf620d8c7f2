from scheduler.node import entry

entry()
