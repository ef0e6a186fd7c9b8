"""Plain ``nn.Module`` networks, built from primitive dicts by :func:`registry.build_net`."""
