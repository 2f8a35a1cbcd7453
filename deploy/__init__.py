"""Gateway deployment files: systemd unit, sysusers, sysctl and systemd-networkd files (``rt service``)."""
