"""pytest plugin (entry point ``pytest11``): fixtures that run a clnet stack on one host."""
