"""The wire protocol to the end-effector controller (issue 5): DBC, transports, simulator."""
