"""Imported by the pools' fork server (``curate.build.tasks.WORKER_PRELOAD``): PyBullet, loaded
through :func:`curate.bullet.import_pybullet`, so that the server prints no banner and every
worker it forks starts with the module loaded."""

from curate.bullet import import_pybullet

import_pybullet()
