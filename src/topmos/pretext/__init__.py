"""Pre-training methods, one module each, behind :class:`topmos.pretext.base.PretextTask`;
:mod:`topmos.pretext.registry` lists them (the one place a new method is registered)."""
