from controller_node.node import entry

entry()
