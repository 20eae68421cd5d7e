"""What every command module shares: the app class and the one error path.

- :class:`App` is a ``typer.Typer`` whose help renders well: docstrings and help texts as
  flowing paragraphs (typer keeps a docstring's line breaks), square brackets shown as written
  (not read as markup), no ``<bool>`` beside a flag.
- Bad input ends as ONE line on stderr, ``Error: <OPTION> <what is wrong>``, exit code 2, no
  traceback: :func:`fail` (or :func:`bad_input` around a domain call) for what a command finds,
  :meth:`Group.main` for what typer finds while parsing (a bad choice or number, an unknown
  option, a missing argument; :func:`usage_error`) instead of click's usage box.

Argument types and parsers used by several commands are in :mod:`drifteval.cli._inputs`.
"""

from __future__ import annotations

import inspect
import sys
from contextlib import contextmanager
from typing import Any, Iterator, NoReturn

import typer
from rich.markup import escape
from typer.core import TyperCommand, TyperGroup

try:  # typer >= 0.24 carries its own click
    from typer._click import exceptions as click_errors
except ImportError:  # pragma: no cover
    from click import exceptions as click_errors


def fail(option: str | None, message: str, code: int = 2) -> NoReturn:
    """Bad input: ``Error: <option> <message>`` on stderr and exit ``code``."""
    typer.echo(f"Error: {option} {message}" if option else f"Error: {message}", err=True)
    raise typer.Exit(code=code)


def one_line(err: BaseException) -> str:
    return " ".join(str(err).split())


@contextmanager
def bad_input(option: str | None, *errors: type[BaseException]) -> Iterator[None]:
    """The domain's ``errors`` raised inside as :func:`fail` lines naming ``option``."""
    try:
        yield
    except typer.Exit:
        raise
    except errors as err:
        fail(option, one_line(err))


# -- the app: help that reads well, parse errors as one line ------------------------------------


def flowing(text: str | None) -> str | None:
    """Paragraphs of ``text`` (a docstring or help) each on one line, markup escaped."""
    if not text:
        return text
    paragraphs = inspect.cleandoc(text).split("\n\n")
    return escape("\n\n".join(" ".join(p.split()) for p in paragraphs))


class _Tidy:
    def format_help(self, ctx, formatter) -> None:
        for param in self.get_params(ctx):
            if getattr(param, "is_flag", False) and param.metavar is None:
                param.metavar = ""  # a flag takes no value
            if param.help and not getattr(param, "_flowing", False):
                param.help, param._flowing = flowing(param.help), True
        super().format_help(ctx, formatter)


class Command(_Tidy, TyperCommand):
    pass


class Group(_Tidy, TyperGroup):
    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True,
             **extra: Any) -> Any:
        """As typer's, but a usage error is one line (:func:`usage_error`), exit code 2."""
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, False, **extra)
        try:
            code = super().main(args, prog_name, complete_var, False, **extra)
        except click_errors.UsageError as err:
            if type(err).__name__ != "NoArgsIsHelpError":  # the help is already shown
                typer.echo(f"Error: {usage_error(err)}", err=True)
            sys.exit(2)
        except click_errors.ClickException as err:
            typer.echo(f"Error: {err.format_message()}", err=True)
            sys.exit(err.exit_code)
        except typer.Abort:
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)


class App(typer.Typer):
    """A command group; its commands' help comes from their docstrings, made :func:`flowing`."""

    def __init__(self, *, help: str | None = None, **kwargs: Any) -> None:
        kwargs.setdefault("no_args_is_help", True)
        super().__init__(cls=Group, help=flowing(help), add_completion=False,
                         pretty_exceptions_show_locals=False, **kwargs)

    def command(self, name: str | None = None, **kwargs: Any):
        kwargs.setdefault("cls", Command)

        def decorator(f):
            kwargs["help"] = flowing(kwargs.get("help") or f.__doc__)
            return typer.Typer.command(self, name, **kwargs)(f)

        return decorator


_BOUNDS = {"greater_than_equal": (">=", "ge"), "less_than_equal": ("<=", "le"),
           "greater_than": (">", "gt"), "less_than": ("<", "lt")}
_TYPES = {"float_parsing": "a number", "int_parsing": "an integer",
          "int_from_float": "an integer", "finite_number": "a finite number"}


def usage_error(err) -> str:
    """One line for a parse error: the option or argument, what is wrong and what is allowed."""
    param, ctx = getattr(err, "param", None), getattr(err, "ctx", None)
    see = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
    if param is None:
        return err.format_message().rstrip(".") + see
    name = max(param.opts, key=len) if param.param_type_name == "option" else (
        (param.metavar or param.name.upper()).rstrip("."))
    if isinstance(err, click_errors.MissingParameter):
        return f"{name} is missing{see}"
    cause = err.__cause__
    detail = cause.errors()[0] if hasattr(cause, "errors") and cause.errors() else None
    if detail is None:  # a check of typer's own (a path's kind) or an older typer
        return f"{name} {err.message.rstrip('.')}"
    got, kind, info = detail.get("input"), detail["type"], detail.get("ctx") or {}
    choices = getattr(getattr(param, "type_descriptor", None), "choices", None)
    if choices:
        allowed = ", ".join(str(getattr(c, "value", c)) for c in choices)
        return f"{name} must be one of {allowed} (got {got!r})"
    if kind == "value_error":  # a parser's own message
        return f"{name} {info['error']}"
    if kind in _BOUNDS:
        symbol, key = _BOUNDS[kind]
        return f"{name} must be {symbol} {info[key]:g} (got {got})"
    what = _TYPES.get(kind)
    return f"{name} must be {what} (got {got!r})" if what else f"{name} {detail['msg']}"
