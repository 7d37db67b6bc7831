"""``python -m hairfield`` runs the command-line interface."""

from hairfield.cli import main

raise SystemExit(main())
