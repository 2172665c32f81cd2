"""Engines: what draws a request's samples (``base.Engine``), and the checkpoints that hold them by kind
(``registry``). The Forecaster runs one pipeline over any of them."""
