from plant_node.node import entry

entry()
