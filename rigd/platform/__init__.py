"""The operating system: real-time scheduling, systemd notification, the journal stream."""
