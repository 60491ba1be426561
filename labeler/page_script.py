"""The labeler page's own scripts: keyboard shortcuts, invite links, notices.

Viser renders HTML without running ``<script>``, so they arrive as the load-error handler of a
hidden image (:func:`page_script_html`), built from constant text only.
"""

from __future__ import annotations

import html
import json

UNDO_BUTTON = "Undo last answer"
"""The undo button's label; a tab shows it only once the person is identified."""
REVEAL_BUTTON = "Show auto label"
"""The button that shows a demo-vs-agent pair's auto label."""
ANSWERS: tuple[tuple[str, str], ...] = (
    ("Left better", "left"),
    ("Right better", "right"),
    ("Equal", "equal"),
    ("Skip", "skip"),
)
"""Answer button labels and the choice each stands for (as shown: before mapping mirrored
sides back)."""
SHORTCUTS: tuple[tuple[tuple[str, ...], str], ...] = (
    (("ArrowLeft", "1", "l"), "Left better"),
    (("ArrowRight", "2", "r"), "Right better"),
    (("3", "e"), "Equal"),
    (("4", "s"), "Skip"),
    (("u", "Backspace"), UNDO_BUTTON),
    ((" ",), "PLAY_PAUSE"),
)
"""Keys -> the button they press (``PLAY_PAUSE``: the Pause/Play button)."""
SHORTCUT_HELP = (
    "Keys: ← or 1 left, → or 2 right, 3 or e equal, 4 or s skip, u undo, space pause/play"
)


NAME_STORAGE_KEY = "dip-rl.labeler"
"""Browser storage key (Viser's per-app storage) under which the server keeps a tab's name, so
a reload, a new tab or a new server process knows the person before showing anything."""
INVITE_STORAGE_KEY = "dip-rl.invite"
"""The same for an invite token (invite-only labelers, :mod:`labeler.gate`)."""
NAME_FIELD, NAME_BUTTON = "Labeler name", "Use this name"
INVITE_FIELD, INVITE_BUTTON = "Invite code", "Use this invite"
TOKEN_PATTERN = r"[A-Za-z0-9_-]{16,200}"
"""What an invite token looks like (``secrets.token_urlsafe``)."""


_FROM_LINK = (
    # An invite link: take the token out of the address bar, type it into the empty invite
    # field and press the button; press again until the page shows a labelling session (its
    # Undo button; the first press can beat the field's value, and on a slow machine the
    # "who is labelling" line may not be drawn yet when the first press is made).
    "var n=null;try{n=new URLSearchParams(location.search).get('invite');"
    "if(n){history.replaceState(null,'',location.pathname);}}catch(_){}"
    "if(n&&PATTERN.test(n)){var k=0,last=0,iv=setInterval(function(){"
    "if(++k>600){clearInterval(iv);return;}"
    "var f=dipName(),b=dipBtn(BUTTON),who=document.querySelector('.dip-who');"
    "if(!f||!b)return;if(last&&!who&&dipBtn(UNDO)){clearInterval(iv);return;}"
    "var now=Date.now();if(last&&now-last<1500)return;"
    "if(f.value!==n){"
    "Object.getOwnPropertyDescriptor(HTMLInputElement.prototype,'value').set.call(f,n);"
    "f.dispatchEvent(new Event('input',{bubbles:true}));}"
    "last=now;setTimeout(function(){b.click();},300);},100);}"
)


INVITE_CHECK_PATH = "/dip-invite-check"
"""What an invite-only page asks the gate for while it cannot reach the server: ``403`` means
the invite it carries is no longer valid (any other answer, or none, that the server is away)."""
_REVOKED_CHECK = (
    # Invite-only, while reconnecting: ask the gate at most every 2 s whether this browser's
    # invite still admits it. A 403 is the gate refusing the invite (revoked or replaced):
    # reload, so the tab shows the gate's line saying so and nothing retries any more.
    "if(!window.__dipAsk){window.__dipAsk=1;"
    f"fetch({json.dumps(INVITE_CHECK_PATH)},{{cache:'no-store',credentials:'same-origin'}})"
    ".then(function(r){if(r.status===403){location.reload();}},function(){})"
    ".then(function(){setTimeout(function(){window.__dipAsk=0;},2000);});}"
)


def page_script_html(invites: bool = False) -> str:
    """A hidden image whose load-error handler runs the page's two scripts.

    Viser renders HTML without running ``<script>``; an inline handler is how page-level code
    gets in. Only constant text goes in here: nothing a user typed.

    1. Keyboard shortcuts (installed once per page): a key presses the labelled button, so every
       rule of a click (the query token, the answer guard) applies to keys too. Keys typed into
       a text field, or into a control that takes keys itself (the frame slider's arrows, the
       speed list), are left alone.
    2. With ``invites``, an invite link's token (``?invite=``) is taken out of the address bar
       (and screenshots), typed into the invite field and *Use this invite* pressed. Remembering
       the person across reloads is the server's job (it keeps the name or token in the
       browser's storage through Viser: :meth:`labeler.session.LabelSession.recall`).
    3. Viser's "software WebGL rendering" notice is closed: the page draws no 3-D scene.
    4. While the server cannot be reached, a banner says so and names the last answer the
       server confirmed (every confirmed answer is in the store; none waits in the page); a
       server that stopped on purpose told the page why first (``.dip-ended``, the run finished
       or the labeler was stopped: :meth:`labeler.session.LabelSession.farewell`), and the
       banner says that instead of "reconnecting". With
       ``invites``, the page asks the gate whether its invite still admits it
       (:data:`INVITE_CHECK_PATH`); refused, it reloads into the gate's line saying the invite
       was revoked or replaced, and nothing retries any more.
    5. Answer buttons under the clips (:func:`labeler.player.answer_row_html`, class
       ``dip-proxy``) press the server's answer buttons of the same label, which are hidden
       while such a proxy is on the page; each proxy is disabled exactly while its server button
       is (the answer guard), kept in step by a ``MutationObserver`` before the page is drawn.
       *Undo last answer* and *Show auto label* get proxies there too, shown only while the
       server has the button.
    6. The strip of empty 3-D viewport that Viser always keeps between the panels is drawn as
       a grey gutter, its canvas taken out of the page.
    """
    keys = {key: label for keys, label in SHORTCUTS for key in keys}
    find_button = (
        "function dipBtn(w){return [].slice.call(document.querySelectorAll('button:not(.dip-proxy)'))"
        ".find(function(x){var s=x.textContent.trim();"
        "return w==='PLAY_PAUSE'?(s==='Pause'||s==='Play'):s===w;});}"
        "function dipName(){var l=[].slice.call(document.querySelectorAll('label'))"
        f".find(function(x){{return x.textContent.trim()==={json.dumps(INVITE_FIELD)};}});"
        "var r=l&&l.closest('.mantine-Flex-root');return r?r.querySelector('input'):null;}"
    )
    pattern = f"new RegExp({json.dumps('^(?:' + TOKEN_PATTERN + ')$')})"
    js = (
        find_button + "if(!window.__dipKeys){window.__dipKeys=1;"
        f"var m={json.dumps(keys)};"
        "document.addEventListener('keydown',function(e){"
        "var t=e.target&&e.target.tagName;if(t==='INPUT'||t==='TEXTAREA'||e.ctrlKey||e.metaKey"
        "||e.altKey)return;"
        # a control that takes keys itself (the frame slider's arrows, the speed list)
        "if(e.target&&e.target.closest&&e.target.closest("
        "'[role=slider],[role=combobox],[role=listbox],[contenteditable=true]'))return;"
        "var want=m[e.key];if(!want)return;"
        "var b=dipBtn(want);if(b){e.preventDefault();b.click();}});"
        "}"
        + (
            _FROM_LINK.replace("PATTERN", pattern)
            .replace("BUTTON", json.dumps(INVITE_BUTTON))
            .replace("UNDO", json.dumps(UNDO_BUTTON))
            if invites
            else ""
        )  # fmt: skip
        # The page draws no 3-D scene: close Viser's notice about software WebGL rendering,
        # which would cover the status panel on machines without a GPU.
        + "var wk=0,wv=setInterval(function(){if(++wk>100){clearInterval(wv);return;}"
        "[].slice.call(document.querySelectorAll('.mantine-Notification-root'))"
        ".forEach(function(x){if(/WebGL/.test(x.textContent)){"
        "var c=x.querySelector('button');if(c){c.click();}else{x.style.display='none';}}});},100);"
        # Proxies under the clips stand in for the server's answer buttons (item 5). A changed
        # value is written only when it differs: the observer sees its own writes.
         + "window.dipPress=function(w){var b=dipBtn(w);if(b&&!b.disabled)b.click();};"
        "if(!window.__dipProxy){window.__dipProxy=1;var dipSync=function(){"
        "[].slice.call(document.querySelectorAll('button.dip-proxy')).forEach(function(p){"
        "var r=dipBtn(p.getAttribute('data-press')),off=!r||r.disabled;"
        "if(p.disabled!==off)p.disabled=off;"
        "if(p.hasAttribute('data-optional')){var gone=r?'':'none';"
        "if(p.style.display!==gone)p.style.display=gone;}"
        "if(r&&r.parentElement.style.display!=='none')r.parentElement.style.display='none';});"
        "var c=document.querySelector('canvas[data-engine]'),w=c&&c.parentElement.parentElement;"
        "if(w&&w.style.display!=='none'){w.style.display='none';"
        "w.parentElement.style.background='#f1f3f5';}};"
        "new MutationObserver(dipSync).observe(document.body,{subtree:true,childList:true,"
        "attributes:true,attributeFilter:['disabled']});dipSync();}"
        # While the server cannot be reached (Viser's header says "Connecting..."), say so
        # above everything, and what was saved: the last answer the server acknowledged.
        "if(!window.__dipOutage){window.__dipOutage=1;setInterval(function(){"
        "var down=[].slice.call(document.querySelectorAll('div,span,p')).some(function(x){"
        "var t=x.textContent.trim();return x.children.length===0&&"
        "(t==='Connecting...'||t==='Inactive');});"
        "var o=document.getElementById('dip-outage');"
        "if(!down){if(o)o.remove();return;}" + (_REVOKED_CHECK if invites else "") + "if(o)return;"
        "var fb=document.querySelector('.dip-feedback'),last=fb?fb.textContent.trim():'';"
        "var saved=last.indexOf('Recorded')>=0?'Saved: '+last.replace('\\u2713','').trim()+'. ':'';"
        # A server that stopped on purpose said why before it went (.dip-ended): say that.
        "var end=document.querySelector('.dip-ended');"
        "o=document.createElement('div');o.id='dip-outage';"
        "o.style.cssText='position:fixed;top:0;left:0;right:0;z-index:100000;padding:8px 12px;"
        "font:14px sans-serif;'+(end?'background:#e7f5ff;color:#1864ab;border-bottom:1px solid "
        "#74c0fc':'background:#fff3bf;color:#5c3c00;border-bottom:1px solid #e8b600');"
        "o.textContent=end?saved+end.textContent.trim():"
        "'The labeler server cannot be reached; reconnecting. '+saved+"
        "'Every answer the page confirmed as Recorded is in the store; nothing else is waiting.';"
        "document.body.appendChild(o);},500);}"
    )
    return f'<img src="data:," alt="" style="display:none" onerror="{html.escape(js)}">'
