"""The lunar-demo CLI (Typer) and browser viewer (Viser)."""
