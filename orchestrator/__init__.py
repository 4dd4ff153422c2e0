"""The fmpy master algorithm and the `memwing` command."""
