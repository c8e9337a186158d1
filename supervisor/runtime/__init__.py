"""The supervisor at run time: the phase machine, halting rules, the Trainer and its ports
(in process and over the bus), the process launcher, the router, the run record."""
