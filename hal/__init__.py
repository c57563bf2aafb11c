"""Hardware abstraction: one Device contract, backends for the simulated rig, serial, CAN, DAQ."""
