"""The client side of the control socket: the standard library only, and rigd.protocol."""
