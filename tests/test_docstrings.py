"""Every public class and function (each module's ``__all__``) has a docstring, and so does every public method
of the classes the package exports."""

import importlib
import inspect
import pkgutil

import granmpc


def _modules():
    for info in pkgutil.walk_packages(granmpc.__path__, "granmpc."):
        if ".study" in info.name or info.name.endswith("__main__"):
            continue  # (the study package is the reproduction's, documented on its own pages)
        yield importlib.import_module(info.name)


def test_every_exported_class_and_function_has_a_docstring():
    missing = []
    for mod in [granmpc, *_modules()]:
        for name in getattr(mod, "__all__", ()):
            obj = getattr(mod, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                if not (obj.__doc__ or "").strip():
                    missing.append(f"{mod.__name__}.{name}")
    assert missing == []


def test_every_public_method_of_the_exported_classes_has_a_docstring():
    missing = []
    for name in granmpc.__all__:
        cls = getattr(granmpc, name)
        if not inspect.isclass(cls) or issubclass(cls, BaseException):
            continue
        for attr, member in vars(cls).items():
            if attr.startswith("_") or not (inspect.isfunction(member) or isinstance(member, (classmethod, property))):
                continue
            fn = member.fget if isinstance(member, property) else getattr(member, "__func__", member)
            if not (inspect.getdoc(fn) or "").strip():
                missing.append(f"{name}.{attr}")
    assert missing == []
